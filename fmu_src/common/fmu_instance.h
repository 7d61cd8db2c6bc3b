/* The project's version-neutral FMU instance core: the co-simulation call-sequence state machine
 * (as a table, fmu_instance.c), logging through a neutral logger, memory through neutral
 * alloc/free functions, variable access by value reference with range checks, FMU state
 * save/restore and (de)serialisation, reset. It knows no FMI version: no fmi2* type or header.
 * An API file (fmi2_api.c) implements one FMI version's functions by translating arguments and
 * statuses and calling this core; a model supplies an fmu_model_t (its variable table, generated
 * from modelDescription/, and a few hooks that only know its equations). Every value lives in the
 * instance: there is no mutable global or static state. */
#ifndef FMU_INSTANCE_H
#define FMU_INSTANCE_H

#include <stddef.h>

#include "fmu_log_categories.h"

/* ---------------------------------------------------------------- neutral types */

/* Status of a core call, in the order FMI uses (OK < Warning < Discard < Error < Fatal). */
typedef enum { FMU_OK, FMU_WARNING, FMU_DISCARD, FMU_ERROR, FMU_FATAL } fmu_status;

/* A value reference (FMI's is an unsigned 32-bit integer in every version). */
typedef unsigned int fmu_vr;

/* The importer's services, as the API file translated them. `message` is finished text (no
 * printf format); an API whose logger takes a format escapes it. `alloc` is calloc-like. */
typedef struct {
    void (*log)(void *env, const char *instance_name, fmu_status status, const char *category,
                const char *message);
    void *(*alloc)(void *env, size_t n, size_t size);
    void (*free)(void *env, void *p);
    void *env; /* passed back to the three functions */
} fmu_callbacks;

typedef enum {
    FMU_PARAMETER,
    FMU_CALCULATEDPARAMETER,
    FMU_INPUT,
    FMU_OUTPUT,
    FMU_LOCAL,
    FMU_INDEPENDENT /* the model's time (FMI 3.0's required independent variable): reads give the FMU's time */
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

/* Instance modes of the co-simulation state machine (FMI 2.0 section 4.2.4; FMI 3.0's
 * co-simulation modes without events map onto the same set: step mode is STEP_COMPLETE, and
 * configuration mode, entered from and left to INSTANTIATED, is CONFIGURATION). */
typedef enum {
    FMU_MODE_INSTANTIATED = 1 << 0,
    FMU_MODE_INIT = 1 << 1,
    FMU_MODE_STEP_COMPLETE = 1 << 2,
    FMU_MODE_STEP_FAILED = 1 << 3,
    FMU_MODE_TERMINATED = 1 << 4,
    FMU_MODE_ERROR = 1 << 5,
    FMU_MODE_CONFIGURATION = 1 << 6 /* only structural parameters could be set: these models have none */
} fmu_mode;

/* The operations the state machine knows; fmu_instance.c has, for each, the modes in which it
 * is allowed and the mode it leads to. */
typedef enum {
    FMU_OP_SET_DEBUG_LOGGING,
    FMU_OP_FREE_INSTANCE,
    FMU_OP_SETUP_EXPERIMENT,
    FMU_OP_ENTER_INITIALIZATION,
    FMU_OP_EXIT_INITIALIZATION,
    FMU_OP_TERMINATE,
    FMU_OP_RESET,
    FMU_OP_GET_VALUES,           /* read variables (every type) */
    FMU_OP_SET_VALUES,           /* write variables (every type) */
    FMU_OP_GET_FMU_STATE,
    FMU_OP_SET_FMU_STATE,
    FMU_OP_FREE_FMU_STATE,
    FMU_OP_SERIALIZE_FMU_STATE,  /* size, serialise, deserialise */
    FMU_OP_GET_DIRECTIONAL_DERIVATIVE,
    FMU_OP_SET_INPUT_DERIVATIVES,
    FMU_OP_GET_OUTPUT_DERIVATIVES,
    FMU_OP_DO_STEP,
    FMU_OP_CANCEL_STEP,
    FMU_OP_GET_STATUS,
    FMU_OP_ENTER_CONFIGURATION,
    FMU_OP_EXIT_CONFIGURATION,
    FMU_N_OPS
} fmu_op;

typedef struct fmu_instance fmu_instance;

/* An input that carries the order-th time derivative of another input over the next step (for an
 * API without input derivatives, FMI 3.0): before each step the core passes its value to the
 * model's set_input_derivative hook, as fmi2SetRealInputDerivatives would. */
typedef struct {
    fmu_vr vr;    /* the derivative input */
    fmu_vr of;    /* the input it is a derivative of */
    int order;
} fmu_derivative_input;

#define FMU_STEP_REFUSED 1

typedef struct {
    const char *model_identifier;
    const char *guid;    /* the instantiation token (FMI 2.0: GUID) */
    size_t n_vars;
    const fmu_var_t *vars;
    size_t n_states;     /* doubles of internal state, saved with the FMU state */
    /* Allocate / free the model's scratch memory (not part of the FMU state). May be NULL. */
    int (*alloc_work)(fmu_instance *inst);
    void (*free_work)(fmu_instance *inst);
    /* Cross-variable checks and derived quantities, when initialisation mode is left, before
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
     * treats this error like any other), anything else puts it in the error state. */
    int (*do_step)(fmu_instance *inst, double t, double h);
    /* Check (apply = 0) or store (apply = 1) the order-th time derivative of input vr for the
     * next step; NULL when the model cannot interpolate its inputs. Return 0 when accepted,
     * else log why. A model forgets them after each successful step (they hold for one step):
     * the core relies on it and passes derivative inputs that are all zero only once. */
    int (*set_input_derivative)(fmu_instance *inst, unsigned vr, int order, double value, int apply);
    /* inputs that carry derivatives of other inputs (mdgen's table; none in an FMI 2.0 build) */
    size_t n_derivative_inputs;
    const fmu_derivative_input *derivative_inputs;
} fmu_model_t;

struct fmu_instance {
    const fmu_model_t *model;
    fmu_callbacks cb;   /* cb.env points to the instance's own copy of the API's environment */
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
    void *api_env;      /* the instance's copy of the API's environment (cb.env), or NULL */
    const char *fn;     /* the API function being executed (fmu_begin's fn): fmu_function() */
    int pass_derivatives; /* the model may still hold derivatives: pass the derivative inputs
                             before the next step even when all are zero */
    int derivative_inputs_set; /* a derivative input may be non-zero: look at them before the next step */
    fmu_vr derivative_vr_min;  /* the least value reference of a derivative input (n_vars: none) */
};

/* The model file defines exactly one of these. */
extern const fmu_model_t FMU_MODEL;

#if defined(__GNUC__)
#define FMU_PRINTF(f, a) __attribute__((format(printf, f, a)))
#else
#define FMU_PRINTF(f, a)
#endif

/* ---------------------------------------------------------------- services for models and APIs */

/* The name of the API function the instance is executing (fmi2DoStep, fmi3DoStep, ...: what the
 * API passed to fmu_begin), for a model's messages; "" before any call. */
const char *fmu_function(const fmu_instance *inst);

/* Log when the category is on; FMU_ERROR, FMU_FATAL and FMU_WARNING always log. */
void fmu_log(fmu_instance *inst, fmu_log_category cat, fmu_status status, const char *fmt, ...)
    FMU_PRINTF(4, 5);

/* Log through callbacks before there is an instance (an instantiation refused by the API). */
void fmu_log_callbacks(const fmu_callbacks *cb, const char *instance_name, fmu_log_category cat,
                       fmu_status status, const char *fmt, ...) FMU_PRINTF(5, 6);

/* Memory through the instance's callbacks (calloc-like). */
void *fmu_calloc(fmu_instance *inst, size_t n, size_t size);
void fmu_free(fmu_instance *inst, void *p);

/* Check that every entry of v[0..n) is finite; logs "<what>[i] is not finite" and returns 0
 * if one is not. */
int fmu_all_finite(fmu_instance *inst, const double *v, size_t n, const char *what);

/* Value reference of the variable called `name`, or -1. */
long fmu_find_var(const fmu_model_t *m, const char *name);

/* ---------------------------------------------------------------- the core's operations
 * `fn` is the API function's name, used in log messages ("<fn>: illegal call sequence: ..."). */

/* The call-sequence check every operation starts with: logs the call (logCalls) and, when op is
 * not allowed in the instance's mode, "<fn>: illegal call sequence: not allowed in state <mode>".
 * 0 when refused (or inst is NULL). An API calls it itself only for functions the core has no
 * operation for (derivatives not offered, status queries). */
int fmu_begin(fmu_instance *inst, fmu_op op, const char *fn);

/* NULL when refused (missing name, token that is not the model's, out of memory), the reason
 * logged through cb. cb->env points to env_size bytes that the instance copies (so they may be
 * temporary); env_size = 0 keeps cb->env as it is. */
fmu_instance *fmu_instantiate(const fmu_model_t *m, const fmu_callbacks *cb, size_t env_size, const char *fn,
                              const char *instance_name, const char *token, int logging_on);
void fmu_free_instance(fmu_instance *inst, const char *fn);

/* Every category when n = 0, else those named (an unknown name refuses the whole call). */
fmu_status fmu_set_debug_logging(fmu_instance *inst, const char *fn, int on, size_t n,
                                 const char *const categories[]);
fmu_status fmu_setup_experiment(fmu_instance *inst, const char *fn, double start_time, int stop_time_defined,
                                double stop_time);
fmu_status fmu_enter_initialization(fmu_instance *inst, const char *fn);
fmu_status fmu_exit_initialization(fmu_instance *inst, const char *fn);
/* Configuration mode (FMI 3.0): entered from and left to the instantiated mode. */
fmu_status fmu_enter_configuration(fmu_instance *inst, const char *fn);
fmu_status fmu_exit_configuration(fmu_instance *inst, const char *fn);
fmu_status fmu_terminate(fmu_instance *inst, const char *fn);
fmu_status fmu_reset(fmu_instance *inst, const char *fn);

fmu_status fmu_get_real(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr, double value[]);
/* All or nothing: a refused value leaves every variable as it was. */
fmu_status fmu_set_real(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr, const double value[]);
/* Access to a type the model has no variable of: OK for nvr = 0, else an error naming `type`. */
fmu_status fmu_no_such_vars(fmu_instance *inst, fmu_op op, const char *fn, const char *type, size_t nvr);

/* FMU states are opaque pointers allocated by the core. */
fmu_status fmu_get_state(fmu_instance *inst, const char *fn, void **state);
fmu_status fmu_set_state(fmu_instance *inst, const char *fn, const void *state);
fmu_status fmu_free_state(fmu_instance *inst, const char *fn, void **state);
fmu_status fmu_serialized_state_size(fmu_instance *inst, const char *fn, const void *state, size_t *size);
fmu_status fmu_serialize_state(fmu_instance *inst, const char *fn, const void *state, void *bytes, size_t size);
fmu_status fmu_deserialize_state(fmu_instance *inst, const char *fn, const void *bytes, size_t size, void **state);

/* The order[i]-th derivatives of inputs vr[i] for the next step, all or nothing. */
fmu_status fmu_set_input_derivatives(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr,
                                     const int order[], const double value[]);

fmu_status fmu_do_step(fmu_instance *inst, const char *fn, double t, double h);
/* The time of the last successful step (fmi2LastSuccessfulTime). */
fmu_status fmu_last_successful_time(fmu_instance *inst, const char *fn, double *value);

#endif /* FMU_INSTANCE_H */
