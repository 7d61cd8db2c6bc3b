/* The FMI 2.0 co-simulation API of every FMU of the project: each fmi2* function translates its
 * arguments and statuses and calls the version-neutral core (fmu_instance.h). What is FMI 2.0's
 * own lives here: the callback structure and its printf-style logger, fmi2Status, fmi2Type, the
 * status queries, and the functions this FMU does not offer. No model knowledge, no state. */
#include "fmi2Functions.h"
#include "fmu_instance.h"

#include <stdlib.h>

#if defined(_WIN32)
#define FMU_EXPORT __declspec(dllexport)
#elif defined(__GNUC__)
#define FMU_EXPORT __attribute__((visibility("default")))
#else
#define FMU_EXPORT
#endif

/* What the neutral callbacks need of the master's fmi2CallbackFunctions; the core keeps a copy
 * per instance (the master's structure need not outlive fmi2Instantiate). */
typedef struct {
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
} fmi2_env;

static fmi2Status to_fmi2(fmu_status s) {
    switch (s) {
    case FMU_OK: return fmi2OK;
    case FMU_WARNING: return fmi2Warning;
    case FMU_DISCARD: return fmi2Discard;
    case FMU_ERROR: return fmi2Error;
    case FMU_FATAL: return fmi2Fatal;
    }
    return fmi2Fatal;
}

/* The FMI 2.0 logger takes a printf format, but many masters (ctypes, .NET) cannot read variadic
 * arguments: pass the finished text as the format, with '%' escaped. */
static void log_fmi2(void *env, const char *instance_name, fmu_status status, const char *category,
                     const char *message) {
    const fmi2_env *e = (const fmi2_env *)env;
    char msg[2048];
    size_t j = 0;
    if (e->logger == NULL) return;
    for (size_t i = 0; message[i] != '\0' && j + 2 < sizeof msg; i++) {
        if (message[i] == '%') msg[j++] = '%';
        msg[j++] = message[i];
    }
    msg[j] = '\0';
    e->logger(e->env, instance_name, to_fmi2(status), category, msg);
}

/* canNotUseMemoryManagementFunctions="true": the FMU allocates with the C library. */
static void *alloc_libc(void *env, size_t n, size_t size) {
    (void)env;
    return calloc(n, size);
}

static void free_libc(void *env, void *p) {
    (void)env;
    free(p);
}

#define INST(c) ((fmu_instance *)(c))

/* ---------------------------------------------------------------- general functions */

FMU_EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
FMU_EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

FMU_EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                          const fmi2String categories[]) {
    return to_fmi2(fmu_set_debug_logging(INST(c), "fmi2SetDebugLogging", loggingOn, nCategories, categories));
}

FMU_EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                         fmi2String fmuResourceLocation,
                                         const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                         fmi2Boolean loggingOn) {
    fmi2_env env;
    fmu_callbacks cb;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL) return NULL; /* no logger to say why */
    env.logger = functions->logger;
    env.env = functions->componentEnvironment;
    cb.log = log_fmi2;
    cb.alloc = alloc_libc;
    cb.free = free_libc;
    cb.env = &env;
    /* the core checks the name first, then the GUID; the interface type is FMI 2.0's, checked
     * here in between (a missing name is reported as such, whatever the type) */
    if (instanceName != NULL && instanceName[0] != '\0' && fmuType != fmi2CoSimulation) {
        fmu_log_callbacks(&cb, instanceName, FMU_LOGSTATUSERROR, FMU_ERROR,
                          "fmi2Instantiate: %s is a co-simulation FMU only (fmuType %d refused)",
                          FMU_MODEL.model_identifier, (int)fmuType);
        return NULL;
    }
    return fmu_instantiate(&FMU_MODEL, &cb, sizeof env, "fmi2Instantiate", instanceName, fmuGUID, loggingOn);
}

FMU_EXPORT void fmi2FreeInstance(fmi2Component c) { fmu_free_instance(INST(c), "fmi2FreeInstance"); }

FMU_EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                          fmi2Real startTime, fmi2Boolean stopTimeDefined,
                                          fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    return to_fmi2(fmu_setup_experiment(INST(c), "fmi2SetupExperiment", startTime, stopTimeDefined, stopTime));
}

FMU_EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    return to_fmi2(fmu_enter_initialization(INST(c), "fmi2EnterInitializationMode"));
}

FMU_EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    return to_fmi2(fmu_exit_initialization(INST(c), "fmi2ExitInitializationMode"));
}

FMU_EXPORT fmi2Status fmi2Terminate(fmi2Component c) { return to_fmi2(fmu_terminate(INST(c), "fmi2Terminate")); }

FMU_EXPORT fmi2Status fmi2Reset(fmi2Component c) { return to_fmi2(fmu_reset(INST(c), "fmi2Reset")); }

/* ---------------------------------------------------------------- variable access */

FMU_EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    return to_fmi2(fmu_get_real(INST(c), "fmi2GetReal", vr, nvr, value));
}

FMU_EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                  const fmi2Real value[]) {
    return to_fmi2(fmu_set_real(INST(c), "fmi2SetReal", vr, nvr, value));
}

FMU_EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)vr; (void)value;
    return to_fmi2(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi2GetInteger", "Integer", nvr));
}
FMU_EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)vr; (void)value;
    return to_fmi2(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi2GetBoolean", "Boolean", nvr));
}
FMU_EXPORT fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    return to_fmi2(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi2GetString", "String", nvr));
}
FMU_EXPORT fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)vr; (void)value;
    return to_fmi2(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi2SetInteger", "Integer", nvr));
}
FMU_EXPORT fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr; (void)value;
    return to_fmi2(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi2SetBoolean", "Boolean", nvr));
}
FMU_EXPORT fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    return to_fmi2(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi2SetString", "String", nvr));
}

/* ---------------------------------------------------------------- FMU state */

FMU_EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    return to_fmi2(fmu_get_state(INST(c), "fmi2GetFMUstate", FMUstate));
}

FMU_EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    return to_fmi2(fmu_set_state(INST(c), "fmi2SetFMUstate", FMUstate));
}

FMU_EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    return to_fmi2(fmu_free_state(INST(c), "fmi2FreeFMUstate", FMUstate));
}

FMU_EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    return to_fmi2(fmu_serialized_state_size(INST(c), "fmi2SerializedFMUstateSize", FMUstate, size));
}

FMU_EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte bytes[], size_t size) {
    return to_fmi2(fmu_serialize_state(INST(c), "fmi2SerializeFMUstate", FMUstate, bytes, size));
}

FMU_EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                              fmi2FMUstate *FMUstate) {
    return to_fmi2(fmu_deserialize_state(INST(c), "fmi2DeSerializeFMUstate", serializedState, size, FMUstate));
}

/* ---------------------------------------------------------------- derivatives */

FMU_EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                                   size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                                   size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    if (!fmu_begin(INST(c), FMU_OP_GET_DIRECTIONAL_DERIVATIVE, "fmi2GetDirectionalDerivative")) return fmi2Error;
    fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR,
            "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
    return fmi2Error;
}

FMU_EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                                  const fmi2Integer order[], const fmi2Real value[]) {
    return to_fmi2(fmu_set_input_derivatives(INST(c), "fmi2SetRealInputDerivatives", vr, nvr, order, value));
}

FMU_EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                                   const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)order; (void)value;
    if (!fmu_begin(INST(c), FMU_OP_GET_OUTPUT_DERIVATIVES, "fmi2GetRealOutputDerivatives")) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR,
            "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

/* ---------------------------------------------------------------- stepping */

FMU_EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                                 fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    return to_fmi2(fmu_do_step(INST(c), "fmi2DoStep", currentCommunicationPoint, communicationStepSize));
}

FMU_EXPORT fmi2Status fmi2CancelStep(fmi2Component c) {
    if (!fmu_begin(INST(c), FMU_OP_CANCEL_STEP, "fmi2CancelStep")) return fmi2Error;
    fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR, "fmi2CancelStep: steps are synchronous; there is nothing to cancel");
    return fmi2Error;
}

/* ---------------------------------------------------------------- status queries */

FMU_EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    if (!fmu_begin(INST(c), FMU_OP_GET_STATUS, "fmi2GetStatus")) return fmi2Error;
    return fmi2Discard; /* fmi2DoStepStatus only exists for asynchronous steps */
}

FMU_EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (s != fmi2LastSuccessfulTime)
        return fmu_begin(INST(c), FMU_OP_GET_STATUS, "fmi2GetRealStatus") ? fmi2Discard : fmi2Error;
    return to_fmi2(fmu_last_successful_time(INST(c), "fmi2GetRealStatus", value));
}

FMU_EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    if (!fmu_begin(INST(c), FMU_OP_GET_STATUS, "fmi2GetIntegerStatus")) return fmi2Error;
    return fmi2Discard;
}

FMU_EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (!fmu_begin(INST(c), FMU_OP_GET_STATUS, "fmi2GetBooleanStatus")) return fmi2Error;
    if (s != fmi2Terminated || value == NULL) return fmi2Discard;
    *value = fmi2False;
    return fmi2OK;
}

FMU_EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value;
    if (!fmu_begin(INST(c), FMU_OP_GET_STATUS, "fmi2GetStringStatus")) return fmi2Error;
    return fmi2Discard;
}
