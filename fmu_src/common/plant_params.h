/* The parameter vector p of the CasADi-generated plant model (fmu_src/model/rled.py, order
 * RLED_PARAM_NAMES), read from an instance's variables by name: the plant FMU's own ("L[1]")
 * or, with a suffix, the controller's nominal values ("L_hat[1]"). */
#ifndef PLANT_PARAMS_H
#define PLANT_PARAMS_H

#include "fmu_instance.h"
#include "rled_params.h"

typedef struct {
    long vr[RLED_N_P];
    double p[RLED_N_P];
} plant_params;

/* Find the value reference of every model parameter; logs the missing one and returns -1. */
int plant_params_map(fmu_instance *inst, plant_params *pp, const char *suffix);

/* p from the instance's current values. */
const double *plant_params_load(const fmu_instance *inst, plant_params *pp);

#endif
