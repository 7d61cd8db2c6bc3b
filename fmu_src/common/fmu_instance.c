/* The version-neutral instance core shared by every FMU of the project (see fmu_instance.h). */
#include "fmu_instance.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

/* Communication points may come from integer nanoseconds: accept this relative mismatch. */
#define COMM_POINT_RTOL 1e-9

static const char *const LOG_NAMES[FMU_N_LOG_CATEGORIES] = FMU_LOG_CATEGORY_NAMES;

/* ---------------------------------------------------------------- the call-sequence state machine */

#define ANY_MODE                                                                       \
    (FMU_MODE_INSTANTIATED | FMU_MODE_INIT | FMU_MODE_STEP_COMPLETE |                  \
     FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED | FMU_MODE_ERROR | FMU_MODE_CONFIGURATION)
#define MASK_GET                                                                       \
    (FMU_MODE_INIT | FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED | \
     FMU_MODE_ERROR)
#define MASK_SET (FMU_MODE_INSTANTIATED | FMU_MODE_INIT | FMU_MODE_STEP_COMPLETE)
#define MASK_STATUS (FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED)

/* For each operation: the modes in which it is allowed, the mode a success leads to and the
 * mode a failure of the model's work (not a refused argument) leads to; 0: the mode is kept. */
typedef struct {
    unsigned allowed;
    fmu_mode next;
    fmu_mode on_failure;
} fmu_transition;

static const fmu_transition TRANSITIONS[FMU_N_OPS] = {
    [FMU_OP_SET_DEBUG_LOGGING] = {ANY_MODE, 0, 0},
    [FMU_OP_FREE_INSTANCE] = {ANY_MODE, 0, 0},
    [FMU_OP_SETUP_EXPERIMENT] = {FMU_MODE_INSTANTIATED, 0, 0},
    [FMU_OP_ENTER_INITIALIZATION] = {FMU_MODE_INSTANTIATED, FMU_MODE_INIT, 0},
    [FMU_OP_EXIT_INITIALIZATION] = {FMU_MODE_INIT, FMU_MODE_STEP_COMPLETE, FMU_MODE_ERROR},
    [FMU_OP_TERMINATE] = {FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED, FMU_MODE_TERMINATED, 0},
    [FMU_OP_RESET] = {ANY_MODE, FMU_MODE_INSTANTIATED, 0},
    [FMU_OP_GET_VALUES] = {MASK_GET, 0, 0},
    [FMU_OP_SET_VALUES] = {MASK_SET, 0, 0},
    [FMU_OP_GET_FMU_STATE] = {ANY_MODE & ~(FMU_MODE_ERROR | FMU_MODE_CONFIGURATION), 0, 0},
    [FMU_OP_SET_FMU_STATE] = {ANY_MODE, 0, 0}, /* leads to the mode saved in the state */
    [FMU_OP_FREE_FMU_STATE] = {ANY_MODE, 0, 0},
    [FMU_OP_SERIALIZE_FMU_STATE] = {ANY_MODE, 0, 0},
    [FMU_OP_GET_DIRECTIONAL_DERIVATIVE] = {MASK_GET, 0, 0},
    [FMU_OP_SET_INPUT_DERIVATIVES] = {MASK_SET, 0, 0},
    [FMU_OP_GET_OUTPUT_DERIVATIVES] = {MASK_GET & ~FMU_MODE_INIT, 0, 0},
    [FMU_OP_DO_STEP] = {FMU_MODE_STEP_COMPLETE, FMU_MODE_STEP_COMPLETE, FMU_MODE_ERROR},
    [FMU_OP_CANCEL_STEP] = {ANY_MODE, 0, 0},
    [FMU_OP_GET_STATUS] = {MASK_STATUS, 0, 0},
    [FMU_OP_ENTER_CONFIGURATION] = {FMU_MODE_INSTANTIATED, FMU_MODE_CONFIGURATION, 0},
    [FMU_OP_EXIT_CONFIGURATION] = {FMU_MODE_CONFIGURATION, FMU_MODE_INSTANTIATED, 0},
};

static void succeed(fmu_instance *inst, fmu_op op) {
    if (TRANSITIONS[op].next != 0) inst->mode = TRANSITIONS[op].next;
}

static void fail(fmu_instance *inst, fmu_op op) {
    if (TRANSITIONS[op].on_failure != 0) inst->mode = TRANSITIONS[op].on_failure;
}

/* ---------------------------------------------------------------- logging, memory */

static void vlog(const fmu_callbacks *cb, const char *name, fmu_log_category cat, fmu_status status,
                 const char *fmt, va_list ap) FMU_PRINTF(5, 0);

static void vlog(const fmu_callbacks *cb, const char *name, fmu_log_category cat, fmu_status status,
                 const char *fmt, va_list ap) {
    char msg[1024];
    vsnprintf(msg, sizeof msg, fmt, ap);
    cb->log(cb->env, name, status, LOG_NAMES[cat], msg);
}

void fmu_log(fmu_instance *inst, fmu_log_category cat, fmu_status status, const char *fmt, ...) {
    va_list ap;
    if (inst == NULL || inst->cb.log == NULL) return;
    if (!inst->log_on[cat] && status != FMU_ERROR && status != FMU_FATAL && status != FMU_WARNING) return;
    va_start(ap, fmt);
    vlog(&inst->cb, inst->name, cat, status, fmt, ap);
    va_end(ap);
}

void fmu_log_callbacks(const fmu_callbacks *cb, const char *instance_name, fmu_log_category cat,
                       fmu_status status, const char *fmt, ...) {
    va_list ap;
    if (cb == NULL || cb->log == NULL) return;
    va_start(ap, fmt);
    vlog(cb, instance_name, cat, status, fmt, ap);
    va_end(ap);
}

#define LOG_CALL(inst, ...) \
    do { if ((inst)->log_on[FMU_LOGCALLS]) fmu_log((inst), FMU_LOGCALLS, FMU_OK, __VA_ARGS__); } while (0)
#define LOG_ERROR(inst, ...) fmu_log((inst), FMU_LOGSTATUSERROR, FMU_ERROR, __VA_ARGS__)

static void *cb_calloc(const fmu_callbacks *cb, size_t n, size_t size) {
    return cb->alloc(cb->env, n == 0 ? 1 : n, size == 0 ? 1 : size);
}

void *fmu_calloc(fmu_instance *inst, size_t n, size_t size) { return cb_calloc(&inst->cb, n, size); }

void fmu_free(fmu_instance *inst, void *p) { inst->cb.free(inst->cb.env, p); }

int fmu_all_finite(fmu_instance *inst, const double *v, size_t n, const char *what) {
    for (size_t i = 0; i < n; i++) {
        if (!isfinite(v[i])) {
            LOG_ERROR(inst, "%s[%zu] is not finite (%g)", what, i + 1, v[i]);
            return 0;
        }
    }
    return 1;
}

long fmu_find_var(const fmu_model_t *m, const char *name) {
    for (size_t i = 0; i < m->n_vars; i++)
        if (strcmp(m->vars[i].name, name) == 0) return (long)i;
    return -1;
}

static const char *mode_name(fmu_mode m) {
    switch (m) {
    case FMU_MODE_INSTANTIATED: return "instantiated";
    case FMU_MODE_INIT: return "initializationMode";
    case FMU_MODE_STEP_COMPLETE: return "stepComplete";
    case FMU_MODE_STEP_FAILED: return "stepFailed";
    case FMU_MODE_TERMINATED: return "terminated";
    case FMU_MODE_ERROR: return "error";
    case FMU_MODE_CONFIGURATION: return "configurationMode";
    }
    return "?";
}

const char *fmu_function(const fmu_instance *inst) {
    return inst != NULL && inst->fn != NULL ? inst->fn : "";
}

int fmu_begin(fmu_instance *inst, fmu_op op, const char *fn) {
    if (inst == NULL) return 0;
    inst->fn = fn;
    LOG_CALL(inst, "%s", fn);
    if (((unsigned)inst->mode & TRANSITIONS[op].allowed) == 0) {
        LOG_ERROR(inst, "%s: illegal call sequence: not allowed in state %s", fn, mode_name(inst->mode));
        return 0;
    }
    return 1;
}

static void set_start_values(fmu_instance *inst) {
    const fmu_model_t *m = inst->model;
    for (size_t i = 0; i < m->n_vars; i++) inst->r[i] = m->vars[i].start;
    memset(inst->x, 0, sizeof(double) * (m->n_states ? m->n_states : 1));
    inst->time = 0.0;
    inst->last_successful_time = 0.0;
    inst->dirty = 1;
    inst->initialized = 0;
    inst->pass_derivatives = 1;
    inst->derivative_inputs_set = 1;
}

/* Bring outputs up to date with the current parameters, inputs and state. */
static int refresh(fmu_instance *inst) {
    const fmu_model_t *m = inst->model;
    if (!inst->dirty) return 1;
    if (inst->mode == FMU_MODE_INIT && !inst->initialized) {
        if (m->init_state(inst) != 0) return 0;
        inst->initialized = 1;
    }
    if (m->calc_outputs(inst) != 0) return 0;
    inst->dirty = 0;
    return 1;
}

/* ---------------------------------------------------------------- life cycle */

fmu_status fmu_set_debug_logging(fmu_instance *inst, const char *fn, int on, size_t n,
                                 const char *const categories[]) {
    if (!fmu_begin(inst, FMU_OP_SET_DEBUG_LOGGING, fn)) return FMU_ERROR;
    if (n > 0 && categories == NULL) {
        LOG_ERROR(inst, "%s: categories is NULL", fn);
        return FMU_ERROR;
    }
    for (size_t k = 0; k < n; k++) {
        int found = 0;
        for (int j = 0; j < FMU_N_LOG_CATEGORIES; j++)
            if (categories[k] != NULL && strcmp(categories[k], LOG_NAMES[j]) == 0) found = 1;
        if (!found) {
            LOG_ERROR(inst, "%s: unknown log category \"%s\"", fn, categories[k] ? categories[k] : "(null)");
            return FMU_ERROR;
        }
    }
    for (int j = 0; j < FMU_N_LOG_CATEGORIES; j++) {
        int selected = n == 0;
        for (size_t k = 0; k < n; k++)
            if (strcmp(categories[k], LOG_NAMES[j]) == 0) selected = 1;
        if (selected) inst->log_on[j] = on ? 1 : 0;
    }
    return FMU_OK;
}

/* Free inst and what it owns with cb (a copy: inst->cb.env may be among what is freed). */
static void release(const fmu_callbacks *cb, fmu_instance *inst) {
    if (inst == NULL) return;
    if (inst->model->free_work != NULL) inst->model->free_work(inst);
    cb->free(cb->env, inst->r);
    cb->free(cb->env, inst->x);
    cb->free(cb->env, inst->name);
    if (inst->api_env != NULL) cb->free(cb->env, inst->api_env);
    cb->free(cb->env, inst);
}

fmu_instance *fmu_instantiate(const fmu_model_t *m, const fmu_callbacks *cb, size_t env_size, const char *fn,
                              const char *instance_name, const char *token, int logging_on) {
    fmu_instance *inst;
    if (cb == NULL || cb->alloc == NULL || cb->free == NULL) return NULL; /* no logger to say why */
    if (instance_name == NULL || instance_name[0] == '\0') {
        fmu_log_callbacks(cb, instance_name ? instance_name : "?", FMU_LOGSTATUSERROR, FMU_ERROR,
                          "%s: missing instance name", fn);
        return NULL;
    }
    if (token == NULL || strcmp(token, m->guid) != 0) {
        fmu_log_callbacks(cb, instance_name, FMU_LOGSTATUSERROR, FMU_ERROR,
                          "%s: instantiation token (GUID) \"%s\" does not match this binary's \"%s\"", fn, token ? token : "(null)",
                          m->guid);
        return NULL;
    }
    inst = (fmu_instance *)cb_calloc(cb, 1, sizeof *inst);
    if (inst == NULL) return NULL;
    inst->model = m;
    inst->cb = *cb;
    inst->name = (char *)cb_calloc(cb, strlen(instance_name) + 1, 1);
    inst->r = (double *)cb_calloc(cb, m->n_vars, sizeof(double));
    inst->x = (double *)cb_calloc(cb, m->n_states, sizeof(double));
    if (env_size > 0) inst->api_env = cb_calloc(cb, 1, env_size);
    if (inst->name != NULL) strcpy(inst->name, instance_name);
    if (inst->api_env != NULL) {
        memcpy(inst->api_env, cb->env, env_size);
        inst->cb.env = inst->api_env;
    }
    if (inst->name == NULL || inst->r == NULL || inst->x == NULL || (env_size > 0 && inst->api_env == NULL) ||
        (m->alloc_work != NULL && m->alloc_work(inst) != 0)) {
        fmu_log_callbacks(cb, instance_name, FMU_LOGSTATUSERROR, FMU_ERROR, "%s: out of memory", fn);
        release(cb, inst);
        return NULL;
    }
    /* loggingOn turns on every category but the call trace, which is asked for by name
     * (fmu_set_debug_logging): tracing every call slows a tight co-simulation loop severalfold */
    for (int j = 0; j < FMU_N_LOG_CATEGORIES; j++) inst->log_on[j] = logging_on && j != FMU_LOGCALLS;
    inst->mode = FMU_MODE_INSTANTIATED;
    inst->fn = fn;
    inst->derivative_vr_min = (fmu_vr)m->n_vars;
    for (size_t k = 0; k < m->n_derivative_inputs; k++)
        if (m->derivative_inputs[k].vr < inst->derivative_vr_min) inst->derivative_vr_min = m->derivative_inputs[k].vr;
    set_start_values(inst);
    LOG_CALL(inst, "%s(\"%s\")", fn, instance_name);
    return inst;
}

void fmu_free_instance(fmu_instance *inst, const char *fn) {
    fmu_callbacks cb;
    if (!fmu_begin(inst, FMU_OP_FREE_INSTANCE, fn)) return;
    cb = inst->cb;
    release(&cb, inst);
}

fmu_status fmu_setup_experiment(fmu_instance *inst, const char *fn, double start_time, int stop_time_defined,
                                double stop_time) {
    if (!fmu_begin(inst, FMU_OP_SETUP_EXPERIMENT, fn)) return FMU_ERROR;
    if (!isfinite(start_time) || (stop_time_defined && (!isfinite(stop_time) || stop_time < start_time))) {
        LOG_ERROR(inst, "%s: invalid startTime %g / stopTime %g", fn, start_time, stop_time);
        return FMU_ERROR;
    }
    inst->time = start_time;
    inst->last_successful_time = start_time;
    return FMU_OK;
}

fmu_status fmu_enter_initialization(fmu_instance *inst, const char *fn) {
    if (!fmu_begin(inst, FMU_OP_ENTER_INITIALIZATION, fn)) return FMU_ERROR;
    succeed(inst, FMU_OP_ENTER_INITIALIZATION);
    inst->dirty = 1;
    inst->initialized = 0;
    return FMU_OK;
}

fmu_status fmu_exit_initialization(fmu_instance *inst, const char *fn) {
    const fmu_model_t *m;
    if (!fmu_begin(inst, FMU_OP_EXIT_INITIALIZATION, fn)) return FMU_ERROR;
    m = inst->model;
    if (m->check_parameters != NULL && m->check_parameters(inst) != 0) {
        fail(inst, FMU_OP_EXIT_INITIALIZATION);
        return FMU_ERROR;
    }
    inst->dirty = 1;
    inst->initialized = 0;
    if (!refresh(inst)) {
        fail(inst, FMU_OP_EXIT_INITIALIZATION);
        return FMU_ERROR;
    }
    succeed(inst, FMU_OP_EXIT_INITIALIZATION);
    fmu_log(inst, FMU_LOGEVENTS, FMU_OK, "initialised at t = %g", inst->time);
    return FMU_OK;
}

fmu_status fmu_enter_configuration(fmu_instance *inst, const char *fn) {
    if (!fmu_begin(inst, FMU_OP_ENTER_CONFIGURATION, fn)) return FMU_ERROR;
    succeed(inst, FMU_OP_ENTER_CONFIGURATION);
    return FMU_OK;
}

fmu_status fmu_exit_configuration(fmu_instance *inst, const char *fn) {
    if (!fmu_begin(inst, FMU_OP_EXIT_CONFIGURATION, fn)) return FMU_ERROR;
    succeed(inst, FMU_OP_EXIT_CONFIGURATION);
    return FMU_OK;
}

fmu_status fmu_terminate(fmu_instance *inst, const char *fn) {
    if (!fmu_begin(inst, FMU_OP_TERMINATE, fn)) return FMU_ERROR;
    succeed(inst, FMU_OP_TERMINATE);
    return FMU_OK;
}

fmu_status fmu_reset(fmu_instance *inst, const char *fn) {
    if (!fmu_begin(inst, FMU_OP_RESET, fn)) return FMU_ERROR;
    set_start_values(inst);
    succeed(inst, FMU_OP_RESET);
    fmu_log(inst, FMU_LOGEVENTS, FMU_OK, "reset to start values");
    return FMU_OK;
}

/* ---------------------------------------------------------------- variable access */

static int check_vrs(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr, const void *values) {
    if (nvr == 0) return 1;
    if (vr == NULL || values == NULL) {
        LOG_ERROR(inst, "%s: NULL array for %zu values", fn, nvr);
        return 0;
    }
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= inst->model->n_vars) {
            LOG_ERROR(inst, "%s: no Real variable has value reference %u", fn, (unsigned)vr[i]);
            return 0;
        }
    }
    return 1;
}

fmu_status fmu_get_real(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr, double value[]) {
    if (!fmu_begin(inst, FMU_OP_GET_VALUES, fn)) return FMU_ERROR;
    if (!check_vrs(inst, fn, vr, nvr, value)) return FMU_ERROR;
    if (inst->mode == FMU_MODE_ERROR) {
        /* after a failed step the state is that of its start: show outputs of that state, or
         * fail like any other read when they cannot be computed (the model logged why) */
        if (inst->dirty && inst->initialized) {
            if (inst->model->calc_outputs(inst) != 0) return FMU_ERROR;
            inst->dirty = 0;
        }
    } else if (!refresh(inst)) {
        return FMU_ERROR;
    }
    for (size_t i = 0; i < nvr; i++)
        value[i] = inst->model->vars[vr[i]].causality == FMU_INDEPENDENT ? inst->time : inst->r[vr[i]];
    return FMU_OK;
}

/* Would `v` be a legal value for variable `vr` now? Logs the reason if not. */
static int settable(fmu_instance *inst, const char *fn, fmu_vr vr, double v) {
    const fmu_var_t *d = &inst->model->vars[vr];
    if (d->causality != FMU_PARAMETER && d->causality != FMU_INPUT) {
        LOG_ERROR(inst, "%s: %s is not a parameter or input and cannot be set", fn, d->name);
        return 0;
    }
    if (d->causality == FMU_PARAMETER && d->variability == FMU_FIXED &&
        inst->mode != FMU_MODE_INSTANTIATED && inst->mode != FMU_MODE_INIT) {
        LOG_ERROR(inst, "%s: %s is a fixed parameter: set it before initialisation mode is left", fn, d->name);
        return 0;
    }
    if (!isfinite(v)) {
        LOG_ERROR(inst, "%s: %s = %.17g refused: not finite", fn, d->name, v);
        return 0;
    }
    if (d->positive && !(v > 0.0)) {
        LOG_ERROR(inst, "%s: %s = %.17g refused: must be > 0", fn, d->name, v);
        return 0;
    }
    if (v < d->min || v > d->max) {
        LOG_ERROR(inst, "%s: %s = %.17g refused: outside [%.17g, %.17g]", fn, d->name, v, d->min, d->max);
        return 0;
    }
    return 1;
}

fmu_status fmu_set_real(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr, const double value[]) {
    if (!fmu_begin(inst, FMU_OP_SET_VALUES, fn)) return FMU_ERROR;
    if (!check_vrs(inst, fn, vr, nvr, value)) return FMU_ERROR;
    /* all or nothing: a refused value leaves every variable as it was */
    for (size_t i = 0; i < nvr; i++)
        if (!settable(inst, fn, vr[i], value[i])) return FMU_ERROR;
    for (size_t i = 0; i < nvr; i++) {
        if (inst->r[vr[i]] != value[i]) {
            inst->r[vr[i]] = value[i];
            inst->dirty = 1;
            if (value[i] != 0.0 && vr[i] >= inst->derivative_vr_min) inst->derivative_inputs_set = 1;
            if (inst->mode == FMU_MODE_INIT) inst->initialized = 0;
        }
    }
    return FMU_OK;
}

fmu_status fmu_no_such_vars(fmu_instance *inst, fmu_op op, const char *fn, const char *type, size_t nvr) {
    if (!fmu_begin(inst, op, fn)) return FMU_ERROR;
    if (nvr == 0) return FMU_OK;
    LOG_ERROR(inst, "%s: this FMU has no %s variables", fn, type);
    return FMU_ERROR;
}

/* ---------------------------------------------------------------- FMU state */

/* Serialised layout (little-endian host order, plain data): header, then r[n_vars], x[n_states],
 * then a 64-bit FNV-1a checksum of everything before it. */
#define STATE_MAGIC 0x31554d46444c4552ULL /* "RLEDFMU1" */
#define STATE_VERSION 1u

typedef struct {
    uint64_t magic;
    uint32_t version;
    uint32_t mode;
    char guid[64];
    uint64_t n_vars;
    uint64_t n_states;
    double time;
    double last_successful_time;
    int32_t dirty;
    int32_t initialized;
} state_header;

typedef struct {
    state_header h;
    double *r;
    double *x;
    const fmu_model_t *model; /* the model that allocated r and x (not serialised) */
} fmu_state;

static size_t serialized_size(const fmu_model_t *m) {
    return sizeof(state_header) + sizeof(double) * (m->n_vars + m->n_states) + sizeof(uint64_t);
}

static uint64_t fnv1a(const unsigned char *p, size_t n) {
    uint64_t h = 1469598103934665603ULL;
    for (size_t i = 0; i < n; i++) {
        h ^= p[i];
        h *= 1099511628211ULL;
    }
    return h;
}

static fmu_state *state_alloc(fmu_instance *inst) {
    const fmu_model_t *m = inst->model;
    fmu_state *s = (fmu_state *)fmu_calloc(inst, 1, sizeof *s);
    if (s == NULL) return NULL;
    s->r = (double *)fmu_calloc(inst, m->n_vars, sizeof(double));
    s->x = (double *)fmu_calloc(inst, m->n_states, sizeof(double));
    if (s->r == NULL || s->x == NULL) {
        fmu_free(inst, s->r);
        fmu_free(inst, s->x);
        fmu_free(inst, s);
        return NULL;
    }
    s->model = m;
    return s;
}

/* Did this model allocate s? Every FMU built from this file shares STATE_MAGIC, so the magic alone
 * does not tell a state of the other FMU (r and x of other sizes) from one of ours. */
static int own_state(const fmu_model_t *m, const fmu_state *s) {
    return s != NULL && s->h.magic == STATE_MAGIC && s->model == m;
}

static void state_free(fmu_instance *inst, fmu_state *s) {
    if (s == NULL) return;
    s->h.magic = 0;
    fmu_free(inst, s->r);
    fmu_free(inst, s->x);
    fmu_free(inst, s);
}

static int valid_mode(uint32_t mode) {
    return mode == FMU_MODE_INSTANTIATED || mode == FMU_MODE_INIT || mode == FMU_MODE_STEP_COMPLETE ||
           mode == FMU_MODE_STEP_FAILED || mode == FMU_MODE_TERMINATED;
}

/* Is s a state of this model with values the FMU could have reached itself? */
static int state_ok(fmu_instance *inst, const fmu_state *s, const char *fn) {
    const fmu_model_t *m = inst->model;
    if (!own_state(m, s) || s->h.version != STATE_VERSION ||
        strncmp(s->h.guid, m->guid, sizeof s->h.guid) != 0 || s->h.n_vars != m->n_vars ||
        s->h.n_states != m->n_states) {
        LOG_ERROR(inst, "%s: not an FMU state of this model (%s)", fn, m->model_identifier);
        return 0;
    }
    if (!valid_mode(s->h.mode) || !isfinite(s->h.time) || !isfinite(s->h.last_successful_time)) {
        LOG_ERROR(inst, "%s: FMU state has an invalid mode or time", fn);
        return 0;
    }
    for (size_t i = 0; i < m->n_vars; i++) {
        const fmu_var_t *d = &m->vars[i];
        int is_set = d->causality == FMU_PARAMETER || d->causality == FMU_INPUT;
        if (!isfinite(s->r[i]) ||
            (is_set && (s->r[i] < d->min || s->r[i] > d->max || (d->positive && !(s->r[i] > 0.0))))) {
            LOG_ERROR(inst, "%s: FMU state holds an invalid value for %s", fn, d->name);
            return 0;
        }
    }
    if (!fmu_all_finite(inst, s->x, m->n_states, "FMU state x")) return 0;
    return 1;
}

fmu_status fmu_get_state(fmu_instance *inst, const char *fn, void **state) {
    const fmu_model_t *m;
    fmu_state *s;
    if (!fmu_begin(inst, FMU_OP_GET_FMU_STATE, fn)) return FMU_ERROR;
    if (state == NULL) {
        LOG_ERROR(inst, "%s: FMUstate is NULL", fn);
        return FMU_ERROR;
    }
    m = inst->model;
    s = (fmu_state *)*state;
    if (s != NULL && !own_state(m, s)) {
        LOG_ERROR(inst, "%s: *FMUstate is neither NULL nor a state of this FMU", fn);
        return FMU_ERROR;
    }
    if (s == NULL) s = state_alloc(inst);
    if (s == NULL) {
        LOG_ERROR(inst, "%s: out of memory", fn);
        return FMU_ERROR;
    }
    memset(&s->h, 0, sizeof s->h);
    s->h.magic = STATE_MAGIC;
    s->h.version = STATE_VERSION;
    s->h.mode = (uint32_t)inst->mode;
    strncpy(s->h.guid, m->guid, sizeof s->h.guid - 1);
    s->h.n_vars = m->n_vars;
    s->h.n_states = m->n_states;
    s->h.time = inst->time;
    s->h.last_successful_time = inst->last_successful_time;
    s->h.dirty = inst->dirty;
    s->h.initialized = inst->initialized;
    memcpy(s->r, inst->r, sizeof(double) * m->n_vars);
    memcpy(s->x, inst->x, sizeof(double) * m->n_states);
    *state = s;
    fmu_log(inst, FMU_LOGEVENTS, FMU_OK, "state saved at t = %g", inst->time);
    return FMU_OK;
}

fmu_status fmu_set_state(fmu_instance *inst, const char *fn, const void *state) {
    const fmu_state *s = (const fmu_state *)state;
    const fmu_model_t *m;
    if (!fmu_begin(inst, FMU_OP_SET_FMU_STATE, fn)) return FMU_ERROR;
    if (!state_ok(inst, s, fn)) return FMU_ERROR;
    m = inst->model;
    inst->mode = (fmu_mode)s->h.mode; /* the transition of this operation: to the saved mode */
    inst->time = s->h.time;
    inst->last_successful_time = s->h.last_successful_time;
    memcpy(inst->r, s->r, sizeof(double) * m->n_vars);
    memcpy(inst->x, s->x, sizeof(double) * m->n_states);
    inst->dirty = 1; /* recompute outputs from the restored state */
    inst->initialized = s->h.initialized;
    inst->pass_derivatives = 1; /* the restored model state may hold derivatives of a refused step */
    inst->derivative_inputs_set = 1;
    fmu_log(inst, FMU_LOGEVENTS, FMU_OK, "state restored at t = %g", inst->time);
    return FMU_OK;
}

fmu_status fmu_free_state(fmu_instance *inst, const char *fn, void **state) {
    if (!fmu_begin(inst, FMU_OP_FREE_FMU_STATE, fn)) return FMU_ERROR;
    if (state == NULL || *state == NULL) return FMU_OK;
    if (!own_state(inst->model, (const fmu_state *)*state)) {
        LOG_ERROR(inst, "%s: not a state of this FMU", fn);
        return FMU_ERROR;
    }
    state_free(inst, (fmu_state *)*state);
    *state = NULL;
    return FMU_OK;
}

fmu_status fmu_serialized_state_size(fmu_instance *inst, const char *fn, const void *state, size_t *size) {
    if (!fmu_begin(inst, FMU_OP_SERIALIZE_FMU_STATE, fn)) return FMU_ERROR;
    if (size == NULL || !own_state(inst->model, (const fmu_state *)state)) {
        LOG_ERROR(inst, "%s: invalid FMU state or size pointer", fn);
        return FMU_ERROR;
    }
    *size = serialized_size(inst->model);
    return FMU_OK;
}

fmu_status fmu_serialize_state(fmu_instance *inst, const char *fn, const void *state, void *bytes, size_t size) {
    const fmu_state *s = (const fmu_state *)state;
    const fmu_model_t *m;
    unsigned char *p = (unsigned char *)bytes;
    uint64_t sum;
    if (!fmu_begin(inst, FMU_OP_SERIALIZE_FMU_STATE, fn)) return FMU_ERROR;
    m = inst->model;
    if (!state_ok(inst, s, fn)) return FMU_ERROR;
    if (bytes == NULL || size < serialized_size(m)) {
        LOG_ERROR(inst, "%s: buffer of %zu bytes, %zu needed", fn, size, serialized_size(m));
        return FMU_ERROR;
    }
    memcpy(p, &s->h, sizeof s->h);
    p += sizeof s->h;
    memcpy(p, s->r, sizeof(double) * m->n_vars);
    p += sizeof(double) * m->n_vars;
    memcpy(p, s->x, sizeof(double) * m->n_states);
    p += sizeof(double) * m->n_states;
    sum = fnv1a((const unsigned char *)bytes, (size_t)(p - (unsigned char *)bytes));
    memcpy(p, &sum, sizeof sum);
    return FMU_OK;
}

fmu_status fmu_deserialize_state(fmu_instance *inst, const char *fn, const void *bytes, size_t size, void **state) {
    const fmu_model_t *m;
    const unsigned char *p = (const unsigned char *)bytes;
    fmu_state *s;
    uint64_t sum;
    if (!fmu_begin(inst, FMU_OP_SERIALIZE_FMU_STATE, fn)) return FMU_ERROR;
    m = inst->model;
    if (bytes == NULL || state == NULL || size != serialized_size(m)) {
        LOG_ERROR(inst, "%s: %zu bytes given, a state of this FMU has %zu", fn, size, serialized_size(m));
        return FMU_ERROR;
    }
    memcpy(&sum, p + size - sizeof sum, sizeof sum);
    if (sum != fnv1a(p, size - sizeof sum)) {
        LOG_ERROR(inst, "%s: checksum mismatch (corrupted state)", fn);
        return FMU_ERROR;
    }
    if (*state != NULL && !own_state(m, (const fmu_state *)*state)) {
        LOG_ERROR(inst, "%s: *FMUstate is neither NULL nor a state of this FMU", fn);
        return FMU_ERROR;
    }
    /* decode into a fresh state and check it before touching *state: a refused state loses nothing */
    s = state_alloc(inst);
    if (s == NULL) {
        LOG_ERROR(inst, "%s: out of memory", fn);
        return FMU_ERROR;
    }
    memcpy(&s->h, p, sizeof s->h);
    s->h.guid[sizeof s->h.guid - 1] = '\0';
    if (s->h.n_vars != m->n_vars || s->h.n_states != m->n_states) {
        LOG_ERROR(inst, "%s: not a state of this model (%s)", fn, m->model_identifier);
        state_free(inst, s);
        return FMU_ERROR;
    }
    memcpy(s->r, p + sizeof s->h, sizeof(double) * m->n_vars);
    memcpy(s->x, p + sizeof s->h + sizeof(double) * m->n_vars, sizeof(double) * m->n_states);
    if (!state_ok(inst, s, fn)) {
        state_free(inst, s);
        return FMU_ERROR;
    }
    if (*state != NULL) state_free(inst, (fmu_state *)*state);
    *state = s;
    return FMU_OK;
}

/* ---------------------------------------------------------------- input derivatives */

fmu_status fmu_set_input_derivatives(fmu_instance *inst, const char *fn, const fmu_vr vr[], size_t nvr,
                                     const int order[], const double value[]) {
    int (*hook)(fmu_instance *, unsigned, int, double, int);
    if (!fmu_begin(inst, FMU_OP_SET_INPUT_DERIVATIVES, fn)) return FMU_ERROR;
    if (nvr == 0) return FMU_OK;
    hook = inst->model->set_input_derivative;
    if (hook == NULL) {
        LOG_ERROR(inst, "%s: inputs are held, not interpolated (canInterpolateInputs=false)", fn);
        return FMU_ERROR;
    }
    if (!check_vrs(inst, fn, vr, nvr, value)) return FMU_ERROR;
    if (order == NULL) {
        LOG_ERROR(inst, "%s: order is NULL", fn);
        return FMU_ERROR;
    }
    /* all or nothing, as fmu_set_real */
    for (size_t i = 0; i < nvr; i++) {
        if (!isfinite(value[i])) {
            LOG_ERROR(inst, "%s: derivative %d of %s = %g refused: not finite", fn, order[i],
                      inst->model->vars[vr[i]].name, value[i]);
            return FMU_ERROR;
        }
        if (hook(inst, vr[i], order[i], value[i], 0) != 0) return FMU_ERROR;
    }
    for (size_t i = 0; i < nvr; i++) hook(inst, vr[i], order[i], value[i], 1);
    return FMU_OK;
}

/* ---------------------------------------------------------------- stepping */

fmu_status fmu_do_step(fmu_instance *inst, const char *fn, double t, double h) {
    if (!fmu_begin(inst, FMU_OP_DO_STEP, fn)) return FMU_ERROR;
    if (inst->log_on[FMU_LOGCALLS]) fmu_log(inst, FMU_LOGCALLS, FMU_OK, "%s(t = %.17g, h = %.17g)", fn, t, h);
    if (!isfinite(t) || fabs(t - inst->time) > COMM_POINT_RTOL * fmax(1.0, fabs(inst->time))) {
        LOG_ERROR(inst, "%s: currentCommunicationPoint %.17g is not the FMU's time %.17g", fn, t, inst->time);
        return FMU_ERROR;
    }
    if (!isfinite(h) || !(h > 0.0) || !isfinite(t + h)) {
        LOG_ERROR(inst, "%s: communicationStepSize %g must be finite and > 0, and t + h finite", fn, h);
        return FMU_ERROR;
    }
    if (inst->derivative_inputs_set || inst->pass_derivatives) {
        /* A model forgets its derivatives after each step, so while every derivative input is zero
         * there is nothing to pass: the inputs are looked at only after a non-zero value was set
         * (the controller's 12 hook calls and the look at its 12 inputs were half of its step) */
        int any = 0;
        for (size_t k = 0; k < inst->model->n_derivative_inputs; k++)
            any |= inst->r[inst->model->derivative_inputs[k].vr] != 0.0;
        if (any || inst->pass_derivatives) {
            for (size_t k = 0; k < inst->model->n_derivative_inputs; k++) {
                const fmu_derivative_input *d = &inst->model->derivative_inputs[k];
                if (inst->model->set_input_derivative(inst, d->of, d->order, inst->r[d->vr], 1) != 0)
                    return FMU_ERROR;
            }
        }
        inst->pass_derivatives = any;
        inst->derivative_inputs_set = any;
    }
    {
        const int rc = inst->model->do_step(inst, t, h);
        if (rc == FMU_STEP_REFUSED) return FMU_ERROR; /* nothing was computed: still usable */
        if (rc != 0) {
            fail(inst, FMU_OP_DO_STEP);
            return FMU_ERROR;
        }
    }
    succeed(inst, FMU_OP_DO_STEP);
    inst->time = t + h;
    inst->last_successful_time = inst->time;
    inst->dirty = 1;
    return FMU_OK;
}

fmu_status fmu_last_successful_time(fmu_instance *inst, const char *fn, double *value) {
    if (!fmu_begin(inst, FMU_OP_GET_STATUS, fn)) return FMU_ERROR;
    if (value == NULL) return FMU_DISCARD;
    *value = inst->last_successful_time;
    return FMU_OK;
}
