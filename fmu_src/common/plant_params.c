#include "plant_params.h"

#include <stdio.h>
#include <string.h>

int plant_params_map(fmu_instance *inst, plant_params *pp, const char *suffix) {
    static const char *const names[RLED_N_P] = RLED_PARAM_NAMES;
    for (int i = 0; i < RLED_N_P; i++) {
        /* "L[1]" + "_hat" -> "L_hat[1]", "m_e" + "_hat" -> "m_e_hat" */
        char name[64];
        const char *br = strchr(names[i], '[');
        if (br != NULL)
            snprintf(name, sizeof name, "%.*s%s%s", (int)(br - names[i]), names[i], suffix, br);
        else
            snprintf(name, sizeof name, "%s%s", names[i], suffix);
        pp->vr[i] = fmu_find_var(inst->model, name);
        if (pp->vr[i] < 0) {
            fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR, "model parameter %s has no variable", name);
            return -1;
        }
    }
    return 0;
}

const double *plant_params_load(const fmu_instance *inst, plant_params *pp) {
    for (int i = 0; i < RLED_N_P; i++) pp->p[i] = inst->r[pp->vr[i]];
    return pp->p;
}
