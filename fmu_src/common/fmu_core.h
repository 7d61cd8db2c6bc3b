/* The project's one FMI 2.0 co-simulation layer: call-sequence state machine, logging through
 * the FMI logger, variable access by value reference with range checks, FMU state save/restore
 * and (de)serialisation. A model supplies an fmu_model_t (its variable table, generated from
 * modelDescription/, and a few hooks that only know its equations); this file knows no
 * equation. Every value lives in the instance: there is no mutable global or static state. */
#ifndef FMU_CORE_H
#define FMU_CORE_H

#include <stddef.h>

#include "fmi2Functions.h"
#include "fmu_log_categories.h"

typedef enum {
    FMU_PARAMETER,
    FMU_CALCULATEDPARAMETER,
    FMU_INPUT,
    FMU_OUTPUT,
    FMU_LOCAL
} fmu_causality;

typedef enum { FMU_FIXED, FMU_TUNABLE, FMU_CONTINUOUS } fmu_variability;

/* One scalar Real variable; its value reference is its index in the model's table. */
typedef struct {
    const char *name;
    fmu_causality causality;
    fmu_variability variability;
    double start;
    double min;    /* inclusive, unless positive */
    double max;    /* inclusive */
    int positive;  /* value must be > 0 */
} fmu_var_t;

/* Instance modes, FMI 2.0 co-simulation state machine (section 4.2.4). */
typedef enum {
    FMU_MODE_INSTANTIATED = 1 << 0,
    FMU_MODE_INIT = 1 << 1,
    FMU_MODE_STEP_COMPLETE = 1 << 2,
    FMU_MODE_STEP_FAILED = 1 << 3,
    FMU_MODE_TERMINATED = 1 << 4,
    FMU_MODE_ERROR = 1 << 5
} fmu_mode;

typedef struct fmu_instance fmu_instance;

#define FMU_STEP_REFUSED 1

typedef struct {
    const char *model_identifier;
    const char *guid;
    size_t n_vars;
    const fmu_var_t *vars;
    size_t n_states;     /* doubles of internal state, saved with the FMU state */
    /* Allocate / free the model's scratch memory (not part of the FMU state). May be NULL. */
    int (*alloc_work)(fmu_instance *inst);
    void (*free_work)(fmu_instance *inst);
    /* Cross-variable checks and derived quantities, at fmi2ExitInitializationMode, before
     * the initial state is fixed. Return 0 when fine; log the reason otherwise. */
    int (*check_parameters)(fmu_instance *inst);
    /* Set the internal state from parameters and inputs (initialisation mode; called again
     * whenever a parameter or input changes before the first step). */
    int (*init_state)(fmu_instance *inst);
    /* Compute outputs and calculated parameters from state, parameters and inputs. */
    int (*calc_outputs)(fmu_instance *inst);
    /* Advance the internal state from t to t + h with inputs held. On failure return non-zero
     * with the state unchanged and the reason logged: FMU_STEP_REFUSED when the step was refused
     * before any work (the FMU stays consistent and accepts a shorter step, though a strict master
     * treats this fmi2Error like any other), anything else puts it in the error state. */
    int (*do_step)(fmu_instance *inst, double t, double h);
    /* Check (apply = 0) or store (apply = 1) the order-th time derivative of input vr for the
     * next step; NULL when the model cannot interpolate its inputs. Return 0 when accepted,
     * else log why. */
    int (*set_input_derivative)(fmu_instance *inst, unsigned vr, int order, double value, int apply);
} fmu_model_t;

struct fmu_instance {
    const fmu_model_t *model;
    fmi2CallbackFunctions cb;
    char *name;
    fmu_mode mode;
    int log_on[FMU_N_LOG_CATEGORIES];
    double time;
    double *r;          /* every variable, by value reference */
    double *x;          /* internal state, n_states */
    int dirty;          /* outputs must be recomputed before the next read */
    int initialized;    /* init_state() has run with the current values */
    double last_successful_time;
    void *work;         /* model scratch, owned by the model */
};

/* The model file defines exactly one of these. */
extern const fmu_model_t FMU_MODEL;

/* Log through the FMI logger when the category is on; fmi2Error/fmi2Warning always log. */
void fmu_log(fmu_instance *inst, fmu_log_category cat, fmi2Status status, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 4, 5)))
#endif
    ;

/* Memory through the master's callbacks (allocateMemory is calloc-like). */
void *fmu_calloc(fmu_instance *inst, size_t n, size_t size);
void fmu_free(fmu_instance *inst, void *p);

/* Check that every entry of v[0..n) is finite; logs "<what>[i] is not finite" and returns 0
 * if one is not. */
int fmu_all_finite(fmu_instance *inst, const double *v, size_t n, const char *what);

/* Value reference of the variable called `name`, or -1. */
long fmu_find_var(const fmu_model_t *m, const char *name);

#endif /* FMU_CORE_H */
