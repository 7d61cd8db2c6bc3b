/* FMI 2.0 co-simulation glue shared by every FMU of the project (see fmu_core.h). */
#include "fmu_core.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if defined(__GNUC__)
#define FMU_EXPORT __attribute__((visibility("default")))
#else
#define FMU_EXPORT
#endif

/* Communication points may come from integer nanoseconds: accept this relative mismatch. */
#define COMM_POINT_RTOL 1e-9

#define ANY_MODE                                                                       \
    (FMU_MODE_INSTANTIATED | FMU_MODE_INIT | FMU_MODE_STEP_COMPLETE |                  \
     FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED | FMU_MODE_ERROR)
#define MASK_GET                                                                       \
    (FMU_MODE_INIT | FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED | \
     FMU_MODE_ERROR)
#define MASK_SET (FMU_MODE_INSTANTIATED | FMU_MODE_INIT | FMU_MODE_STEP_COMPLETE)
#define MASK_STATE ANY_MODE

static const char *const LOG_NAMES[FMU_N_LOG_CATEGORIES] = FMU_LOG_CATEGORY_NAMES;

/* ---------------------------------------------------------------- logging, memory */

void fmu_log(fmu_instance *inst, fmu_log_category cat, fmi2Status status, const char *fmt, ...) {
    char buf[1024], msg[2 * sizeof buf];
    size_t j = 0;
    va_list ap;
    if (inst == NULL || inst->cb.logger == NULL) return;
    if (!inst->log_on[cat] && status != fmi2Error && status != fmi2Fatal && status != fmi2Warning)
        return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    /* The logger takes a printf format, but many masters (ctypes, .NET) cannot read variadic
     * arguments: pass the finished text as the format, with '%' escaped. */
    for (size_t i = 0; buf[i] != '\0' && j + 2 < sizeof msg; i++) {
        if (buf[i] == '%') msg[j++] = '%';
        msg[j++] = buf[i];
    }
    msg[j] = '\0';
    inst->cb.logger(inst->cb.componentEnvironment, inst->name, status, LOG_NAMES[cat], msg);
}

#define LOG_CALL(inst, ...) \
    do { if ((inst)->log_on[FMU_LOGCALLS]) fmu_log((inst), FMU_LOGCALLS, fmi2OK, __VA_ARGS__); } while (0)
#define LOG_ERROR(inst, ...) fmu_log((inst), FMU_LOGSTATUSERROR, fmi2Error, __VA_ARGS__)

/* canNotUseMemoryManagementFunctions="true": the FMU allocates with the C library. */
void *fmu_calloc(fmu_instance *inst, size_t n, size_t size) {
    (void)inst;
    return calloc(n == 0 ? 1 : n, size == 0 ? 1 : size);
}

void fmu_free(fmu_instance *inst, void *p) {
    (void)inst;
    free(p);
}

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
    }
    return "?";
}

/* The call-sequence check of every function that takes an instance. */
static int allowed(fmu_instance *inst, const char *fn, unsigned mask) {
    if (inst == NULL) return 0;
    LOG_CALL(inst, "%s", fn);
    if (((unsigned)inst->mode & mask) == 0) {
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

/* ---------------------------------------------------------------- general functions */

FMU_EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
FMU_EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

FMU_EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                          const fmi2String categories[]) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2SetDebugLogging", ANY_MODE)) return fmi2Error;
    if (nCategories > 0 && categories == NULL) {
        LOG_ERROR(inst, "fmi2SetDebugLogging: categories is NULL");
        return fmi2Error;
    }
    for (size_t k = 0; k < nCategories; k++) {
        int found = 0;
        for (int j = 0; j < FMU_N_LOG_CATEGORIES; j++)
            if (categories[k] != NULL && strcmp(categories[k], LOG_NAMES[j]) == 0) found = 1;
        if (!found) {
            LOG_ERROR(inst, "fmi2SetDebugLogging: unknown log category \"%s\"",
                      categories[k] ? categories[k] : "(null)");
            return fmi2Error;
        }
    }
    for (int j = 0; j < FMU_N_LOG_CATEGORIES; j++) {
        int selected = nCategories == 0;
        for (size_t k = 0; k < nCategories; k++)
            if (strcmp(categories[k], LOG_NAMES[j]) == 0) selected = 1;
        if (selected) inst->log_on[j] = loggingOn ? 1 : 0;
    }
    return fmi2OK;
}

FMU_EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                         fmi2String fmuResourceLocation,
                                         const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                         fmi2Boolean loggingOn) {
    const fmu_model_t *m = &FMU_MODEL;
    fmu_instance tmp, *inst;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL) return NULL; /* no logger to say why */
    memset(&tmp, 0, sizeof tmp);
    tmp.cb = *functions;
    tmp.name = (char *)(instanceName ? instanceName : "?");
    if (instanceName == NULL || instanceName[0] == '\0') {
        fmu_log(&tmp, FMU_LOGSTATUSERROR, fmi2Error, "fmi2Instantiate: missing instance name");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        fmu_log(&tmp, FMU_LOGSTATUSERROR, fmi2Error,
                "fmi2Instantiate: %s is a co-simulation FMU only (fmuType %d refused)",
                m->model_identifier, (int)fmuType);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, m->guid) != 0) {
        fmu_log(&tmp, FMU_LOGSTATUSERROR, fmi2Error,
                "fmi2Instantiate: GUID \"%s\" does not match this binary's \"%s\"",
                fmuGUID ? fmuGUID : "(null)", m->guid);
        return NULL;
    }
    inst = (fmu_instance *)calloc(1, sizeof *inst);
    if (inst == NULL) return NULL;
    inst->model = m;
    inst->cb = *functions;
    inst->name = (char *)malloc(strlen(instanceName) + 1);
    inst->r = (double *)calloc(m->n_vars ? m->n_vars : 1, sizeof(double));
    inst->x = (double *)calloc(m->n_states ? m->n_states : 1, sizeof(double));
    if (inst->name == NULL || inst->r == NULL || inst->x == NULL ||
        (m->alloc_work != NULL && m->alloc_work(inst) != 0)) {
        fmu_log(&tmp, FMU_LOGSTATUSERROR, fmi2Error, "fmi2Instantiate: out of memory");
        if (m->free_work != NULL) m->free_work(inst);
        free(inst->name);
        free(inst->r);
        free(inst->x);
        free(inst);
        return NULL;
    }
    strcpy(inst->name, instanceName);
    /* loggingOn turns on every category but the call trace, which is asked for by name
     * (fmi2SetDebugLogging): tracing every call slows a tight co-simulation loop severalfold */
    for (int j = 0; j < FMU_N_LOG_CATEGORIES; j++) inst->log_on[j] = loggingOn && j != FMU_LOGCALLS;
    inst->mode = FMU_MODE_INSTANTIATED;
    set_start_values(inst);
    LOG_CALL(inst, "fmi2Instantiate(\"%s\")", instanceName);
    return inst;
}

FMU_EXPORT void fmi2FreeInstance(fmi2Component c) {
    fmu_instance *inst = (fmu_instance *)c;
    if (inst == NULL) return;
    LOG_CALL(inst, "fmi2FreeInstance");
    if (inst->model->free_work != NULL) inst->model->free_work(inst);
    free(inst->r);
    free(inst->x);
    free(inst->name);
    free(inst);
}

FMU_EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                          fmi2Real startTime, fmi2Boolean stopTimeDefined,
                                          fmi2Real stopTime) {
    fmu_instance *inst = (fmu_instance *)c;
    (void)toleranceDefined;
    (void)tolerance;
    if (!allowed(inst, "fmi2SetupExperiment", FMU_MODE_INSTANTIATED)) return fmi2Error;
    if (!isfinite(startTime) || (stopTimeDefined && (!isfinite(stopTime) || stopTime < startTime))) {
        LOG_ERROR(inst, "fmi2SetupExperiment: invalid startTime %g / stopTime %g", startTime, stopTime);
        return fmi2Error;
    }
    inst->time = startTime;
    inst->last_successful_time = startTime;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2EnterInitializationMode", FMU_MODE_INSTANTIATED)) return fmi2Error;
    inst->mode = FMU_MODE_INIT;
    inst->dirty = 1;
    inst->initialized = 0;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    fmu_instance *inst = (fmu_instance *)c;
    const fmu_model_t *m;
    if (!allowed(inst, "fmi2ExitInitializationMode", FMU_MODE_INIT)) return fmi2Error;
    m = inst->model;
    if (m->check_parameters != NULL && m->check_parameters(inst) != 0) {
        inst->mode = FMU_MODE_ERROR;
        return fmi2Error;
    }
    inst->dirty = 1;
    inst->initialized = 0;
    if (!refresh(inst)) {
        inst->mode = FMU_MODE_ERROR;
        return fmi2Error;
    }
    inst->mode = FMU_MODE_STEP_COMPLETE;
    fmu_log(inst, FMU_LOGEVENTS, fmi2OK, "initialised at t = %g", inst->time);
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2Terminate(fmi2Component c) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2Terminate", FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED)) return fmi2Error;
    inst->mode = FMU_MODE_TERMINATED;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2Reset(fmi2Component c) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2Reset", ANY_MODE)) return fmi2Error;
    set_start_values(inst);
    inst->mode = FMU_MODE_INSTANTIATED;
    fmu_log(inst, FMU_LOGEVENTS, fmi2OK, "reset to start values");
    return fmi2OK;
}

/* ---------------------------------------------------------------- variable access */

static int check_vrs(fmu_instance *inst, const char *fn, const fmi2ValueReference vr[], size_t nvr,
                     const void *values) {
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

FMU_EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2GetReal", MASK_GET)) return fmi2Error;
    if (!check_vrs(inst, "fmi2GetReal", vr, nvr, value)) return fmi2Error;
    if (inst->mode == FMU_MODE_ERROR) {
        /* after a failed step the state is that of its start: show outputs of that state, or
         * fail like any other read when they cannot be computed (the model logged why) */
        if (inst->dirty && inst->initialized) {
            if (inst->model->calc_outputs(inst) != 0) return fmi2Error;
            inst->dirty = 0;
        }
    } else if (!refresh(inst)) {
        return fmi2Error;
    }
    for (size_t i = 0; i < nvr; i++) value[i] = inst->r[vr[i]];
    return fmi2OK;
}

/* Would `v` be a legal value for variable `vr` now? Logs the reason if not. */
static int settable(fmu_instance *inst, fmi2ValueReference vr, double v) {
    const fmu_var_t *d = &inst->model->vars[vr];
    if (d->causality != FMU_PARAMETER && d->causality != FMU_INPUT) {
        LOG_ERROR(inst, "fmi2SetReal: %s is not a parameter or input and cannot be set", d->name);
        return 0;
    }
    if (d->causality == FMU_PARAMETER && d->variability == FMU_FIXED &&
        inst->mode != FMU_MODE_INSTANTIATED && inst->mode != FMU_MODE_INIT) {
        LOG_ERROR(inst, "fmi2SetReal: %s is a fixed parameter: set it before fmi2ExitInitializationMode",
                  d->name);
        return 0;
    }
    if (!isfinite(v)) {
        LOG_ERROR(inst, "fmi2SetReal: %s = %.17g refused: not finite", d->name, v);
        return 0;
    }
    if (d->positive && !(v > 0.0)) {
        LOG_ERROR(inst, "fmi2SetReal: %s = %.17g refused: must be > 0", d->name, v);
        return 0;
    }
    if (v < d->min || v > d->max) {
        LOG_ERROR(inst, "fmi2SetReal: %s = %.17g refused: outside [%.17g, %.17g]", d->name, v, d->min, d->max);
        return 0;
    }
    return 1;
}

FMU_EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                  const fmi2Real value[]) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2SetReal", MASK_SET)) return fmi2Error;
    if (!check_vrs(inst, "fmi2SetReal", vr, nvr, value)) return fmi2Error;
    /* all or nothing: a refused value leaves every variable as it was */
    for (size_t i = 0; i < nvr; i++)
        if (!settable(inst, vr[i], value[i])) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (inst->r[vr[i]] != value[i]) {
            inst->r[vr[i]] = value[i];
            inst->dirty = 1;
            if (inst->mode == FMU_MODE_INIT) inst->initialized = 0;
        }
    }
    return fmi2OK;
}

static fmi2Status no_such_vars(fmu_instance *inst, const char *fn, const char *type, size_t nvr,
                               unsigned mask, const void *vr, const void *values) {
    if (!allowed(inst, fn, mask)) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    (void)vr;
    (void)values;
    LOG_ERROR(inst, "%s: this FMU has no %s variables", fn, type);
    return fmi2Error;
}

FMU_EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    return no_such_vars((fmu_instance *)c, "fmi2GetInteger", "Integer", nvr, MASK_GET, vr, value);
}
FMU_EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    return no_such_vars((fmu_instance *)c, "fmi2GetBoolean", "Boolean", nvr, MASK_GET, vr, value);
}
FMU_EXPORT fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    return no_such_vars((fmu_instance *)c, "fmi2GetString", "String", nvr, MASK_GET, vr, value);
}
FMU_EXPORT fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    return no_such_vars((fmu_instance *)c, "fmi2SetInteger", "Integer", nvr, MASK_SET, vr, value);
}
FMU_EXPORT fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    return no_such_vars((fmu_instance *)c, "fmi2SetBoolean", "Boolean", nvr, MASK_SET, vr, value);
}
FMU_EXPORT fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    return no_such_vars((fmu_instance *)c, "fmi2SetString", "String", nvr, MASK_SET, vr, value);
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

static fmu_state *state_alloc(const fmu_model_t *m) {
    fmu_state *s = (fmu_state *)calloc(1, sizeof *s);
    if (s == NULL) return NULL;
    s->r = (double *)calloc(m->n_vars ? m->n_vars : 1, sizeof(double));
    s->x = (double *)calloc(m->n_states ? m->n_states : 1, sizeof(double));
    if (s->r == NULL || s->x == NULL) {
        free(s->r);
        free(s->x);
        free(s);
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

static void state_free(fmu_state *s) {
    if (s == NULL) return;
    s->h.magic = 0;
    free(s->r);
    free(s->x);
    free(s);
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

FMU_EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    fmu_instance *inst = (fmu_instance *)c;
    const fmu_model_t *m;
    fmu_state *s;
    if (!allowed(inst, "fmi2GetFMUstate", MASK_STATE & ~FMU_MODE_ERROR)) return fmi2Error;
    if (FMUstate == NULL) {
        LOG_ERROR(inst, "fmi2GetFMUstate: FMUstate is NULL");
        return fmi2Error;
    }
    m = inst->model;
    s = (fmu_state *)*FMUstate;
    if (s != NULL && !own_state(m, s)) {
        LOG_ERROR(inst, "fmi2GetFMUstate: *FMUstate is neither NULL nor a state of this FMU");
        return fmi2Error;
    }
    if (s == NULL) s = state_alloc(m);
    if (s == NULL) {
        LOG_ERROR(inst, "fmi2GetFMUstate: out of memory");
        return fmi2Error;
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
    *FMUstate = s;
    fmu_log(inst, FMU_LOGEVENTS, fmi2OK, "state saved at t = %g", inst->time);
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    fmu_instance *inst = (fmu_instance *)c;
    const fmu_state *s = (const fmu_state *)FMUstate;
    const fmu_model_t *m;
    if (!allowed(inst, "fmi2SetFMUstate", MASK_STATE)) return fmi2Error;
    if (!state_ok(inst, s, "fmi2SetFMUstate")) return fmi2Error;
    m = inst->model;
    inst->mode = (fmu_mode)s->h.mode;
    inst->time = s->h.time;
    inst->last_successful_time = s->h.last_successful_time;
    memcpy(inst->r, s->r, sizeof(double) * m->n_vars);
    memcpy(inst->x, s->x, sizeof(double) * m->n_states);
    inst->dirty = 1; /* recompute outputs from the restored state */
    inst->initialized = s->h.initialized;
    fmu_log(inst, FMU_LOGEVENTS, fmi2OK, "state restored at t = %g", inst->time);
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2FreeFMUstate", MASK_STATE)) return fmi2Error;
    if (FMUstate == NULL || *FMUstate == NULL) return fmi2OK;
    if (!own_state(inst->model, (const fmu_state *)*FMUstate)) {
        LOG_ERROR(inst, "fmi2FreeFMUstate: not a state of this FMU");
        return fmi2Error;
    }
    state_free((fmu_state *)*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2SerializedFMUstateSize", MASK_STATE)) return fmi2Error;
    if (size == NULL || !own_state(inst->model, (const fmu_state *)FMUstate)) {
        LOG_ERROR(inst, "fmi2SerializedFMUstateSize: invalid FMU state or size pointer");
        return fmi2Error;
    }
    *size = serialized_size(inst->model);
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte bytes[], size_t size) {
    fmu_instance *inst = (fmu_instance *)c;
    const fmu_state *s = (const fmu_state *)FMUstate;
    const fmu_model_t *m;
    unsigned char *p = (unsigned char *)bytes;
    uint64_t sum;
    if (!allowed(inst, "fmi2SerializeFMUstate", MASK_STATE)) return fmi2Error;
    m = inst->model;
    if (!state_ok(inst, s, "fmi2SerializeFMUstate")) return fmi2Error;
    if (bytes == NULL || size < serialized_size(m)) {
        LOG_ERROR(inst, "fmi2SerializeFMUstate: buffer of %zu bytes, %zu needed", size, serialized_size(m));
        return fmi2Error;
    }
    memcpy(p, &s->h, sizeof s->h);
    p += sizeof s->h;
    memcpy(p, s->r, sizeof(double) * m->n_vars);
    p += sizeof(double) * m->n_vars;
    memcpy(p, s->x, sizeof(double) * m->n_states);
    p += sizeof(double) * m->n_states;
    sum = fnv1a((const unsigned char *)bytes, (size_t)(p - (unsigned char *)bytes));
    memcpy(p, &sum, sizeof sum);
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                              fmi2FMUstate *FMUstate) {
    fmu_instance *inst = (fmu_instance *)c;
    const fmu_model_t *m;
    const unsigned char *p = (const unsigned char *)serializedState;
    fmu_state *s;
    uint64_t sum;
    if (!allowed(inst, "fmi2DeSerializeFMUstate", MASK_STATE)) return fmi2Error;
    m = inst->model;
    if (serializedState == NULL || FMUstate == NULL || size != serialized_size(m)) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: %zu bytes given, a state of this FMU has %zu", size,
                  serialized_size(m));
        return fmi2Error;
    }
    memcpy(&sum, p + size - sizeof sum, sizeof sum);
    if (sum != fnv1a(p, size - sizeof sum)) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: checksum mismatch (corrupted state)");
        return fmi2Error;
    }
    if (*FMUstate != NULL && !own_state(m, (const fmu_state *)*FMUstate)) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: *FMUstate is neither NULL nor a state of this FMU");
        return fmi2Error;
    }
    /* decode into a fresh state and check it before touching *FMUstate: a refused state loses nothing */
    s = state_alloc(m);
    if (s == NULL) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: out of memory");
        return fmi2Error;
    }
    memcpy(&s->h, p, sizeof s->h);
    s->h.guid[sizeof s->h.guid - 1] = '\0';
    if (s->h.n_vars != m->n_vars || s->h.n_states != m->n_states) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: not a state of this model (%s)", m->model_identifier);
        state_free(s);
        return fmi2Error;
    }
    memcpy(s->r, p + sizeof s->h, sizeof(double) * m->n_vars);
    memcpy(s->x, p + sizeof s->h + sizeof(double) * m->n_vars, sizeof(double) * m->n_states);
    if (!state_ok(inst, s, "fmi2DeSerializeFMUstate")) {
        state_free(s);
        return fmi2Error;
    }
    if (*FMUstate != NULL) state_free((fmu_state *)*FMUstate);
    *FMUstate = s;
    return fmi2OK;
}

/* ---------------------------------------------------------------- derivatives (not offered) */

FMU_EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                                   size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                                   size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    fmu_instance *inst = (fmu_instance *)c;
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    if (!allowed(inst, "fmi2GetDirectionalDerivative", MASK_GET)) return fmi2Error;
    LOG_ERROR(inst, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
    return fmi2Error;
}

FMU_EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                                  const fmi2Integer order[], const fmi2Real value[]) {
    fmu_instance *inst = (fmu_instance *)c;
    int (*hook)(fmu_instance *, unsigned, int, double, int);
    if (!allowed(inst, "fmi2SetRealInputDerivatives", MASK_SET)) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    hook = inst->model->set_input_derivative;
    if (hook == NULL) {
        LOG_ERROR(inst, "fmi2SetRealInputDerivatives: inputs are held, not interpolated (canInterpolateInputs=false)");
        return fmi2Error;
    }
    if (!check_vrs(inst, "fmi2SetRealInputDerivatives", vr, nvr, value)) return fmi2Error;
    if (order == NULL) {
        LOG_ERROR(inst, "fmi2SetRealInputDerivatives: order is NULL");
        return fmi2Error;
    }
    /* all or nothing, as fmi2SetReal */
    for (size_t i = 0; i < nvr; i++) {
        if (!isfinite(value[i])) {
            LOG_ERROR(inst, "fmi2SetRealInputDerivatives: derivative %d of %s = %g refused: not finite", (int)order[i],
                      inst->model->vars[vr[i]].name, value[i]);
            return fmi2Error;
        }
        if (hook(inst, vr[i], (int)order[i], value[i], 0) != 0) return fmi2Error;
    }
    for (size_t i = 0; i < nvr; i++) hook(inst, vr[i], (int)order[i], value[i], 1);
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                                   const fmi2Integer order[], fmi2Real value[]) {
    fmu_instance *inst = (fmu_instance *)c;
    (void)vr; (void)order; (void)value;
    if (!allowed(inst, "fmi2GetRealOutputDerivatives",
                 FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED | FMU_MODE_ERROR))
        return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR(inst, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

/* ---------------------------------------------------------------- stepping */

FMU_EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                                 fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    fmu_instance *inst = (fmu_instance *)c;
    double t = currentCommunicationPoint, h = communicationStepSize;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!allowed(inst, "fmi2DoStep", FMU_MODE_STEP_COMPLETE)) return fmi2Error;
    if (inst->log_on[FMU_LOGCALLS]) fmu_log(inst, FMU_LOGCALLS, fmi2OK, "fmi2DoStep(t = %.17g, h = %.17g)", t, h);
    if (!isfinite(t) || fabs(t - inst->time) > COMM_POINT_RTOL * fmax(1.0, fabs(inst->time))) {
        LOG_ERROR(inst, "fmi2DoStep: currentCommunicationPoint %.17g is not the FMU's time %.17g", t, inst->time);
        return fmi2Error;
    }
    if (!isfinite(h) || !(h > 0.0) || !isfinite(t + h)) {
        LOG_ERROR(inst, "fmi2DoStep: communicationStepSize %g must be finite and > 0, and t + h finite", h);
        return fmi2Error;
    }
    {
        const int rc = inst->model->do_step(inst, t, h);
        if (rc == FMU_STEP_REFUSED) return fmi2Error; /* nothing was computed: still usable */
        if (rc != 0) {
            inst->mode = FMU_MODE_ERROR;
            return fmi2Error;
        }
    }
    inst->time = t + h;
    inst->last_successful_time = inst->time;
    inst->dirty = 1;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2CancelStep(fmi2Component c) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2CancelStep", ANY_MODE)) return fmi2Error;
    LOG_ERROR(inst, "fmi2CancelStep: steps are synchronous; there is nothing to cancel");
    return fmi2Error;
}

FMU_EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    fmu_instance *inst = (fmu_instance *)c;
    (void)s; (void)value;
    if (!allowed(inst, "fmi2GetStatus", FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED))
        return fmi2Error;
    return fmi2Discard; /* fmi2DoStepStatus only exists for asynchronous steps */
}

FMU_EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2GetRealStatus", FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED))
        return fmi2Error;
    if (s != fmi2LastSuccessfulTime || value == NULL) return fmi2Discard;
    *value = inst->last_successful_time;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    fmu_instance *inst = (fmu_instance *)c;
    (void)s; (void)value;
    if (!allowed(inst, "fmi2GetIntegerStatus", FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED))
        return fmi2Error;
    return fmi2Discard;
}

FMU_EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    fmu_instance *inst = (fmu_instance *)c;
    if (!allowed(inst, "fmi2GetBooleanStatus", FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED))
        return fmi2Error;
    if (s != fmi2Terminated || value == NULL) return fmi2Discard;
    *value = fmi2False;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    fmu_instance *inst = (fmu_instance *)c;
    (void)s; (void)value;
    if (!allowed(inst, "fmi2GetStringStatus", FMU_MODE_STEP_COMPLETE | FMU_MODE_STEP_FAILED | FMU_MODE_TERMINATED))
        return fmi2Error;
    return fmi2Discard;
}
