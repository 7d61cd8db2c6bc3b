/* The FMI 3.0 co-simulation API of every FMU of the project: each fmi3* function translates its
 * arguments and statuses and calls the version-neutral core (fmu_instance.h), like fmi2_api.c.
 * What is FMI 3.0's own lives here: the logger without a format or instance name, the
 * instantiation arguments of co-simulation (no event mode, no early return, no intermediate
 * variables), fmi3EnterInitializationMode's experiment arguments, fmi3DoStep's out-arguments,
 * configuration mode, the variable types the models do not have, and the functions they do not
 * offer. Every function of fmi3Functions.h is exported (those of model exchange and scheduled
 * execution refuse, at the end of the file). No model knowledge, no state. */
#include "fmi3Functions.h"
#include "fmu_instance.h"

#include <stdlib.h>

#if defined(_WIN32)
#define FMU_EXPORT __declspec(dllexport)
#elif defined(__GNUC__)
#define FMU_EXPORT __attribute__((visibility("default")))
#else
#define FMU_EXPORT
#endif

/* What the neutral callbacks need of the master's arguments; the core keeps a copy per instance. */
typedef struct {
    fmi3LogMessageCallback logger;
    fmi3InstanceEnvironment env;
} fmi3_env;

static fmi3Status to_fmi3(fmu_status s) {
    switch (s) {
    case FMU_OK: return fmi3OK;
    case FMU_WARNING: return fmi3Warning;
    case FMU_DISCARD: return fmi3Discard;
    case FMU_ERROR: return fmi3Error;
    case FMU_FATAL: return fmi3Fatal;
    }
    return fmi3Fatal;
}

/* FMI 3.0's logger takes finished text: no format, no instance name (the environment says which). */
static void log_fmi3(void *env, const char *instance_name, fmu_status status, const char *category,
                     const char *message) {
    const fmi3_env *e = (const fmi3_env *)env;
    (void)instance_name;
    if (e->logger != NULL) e->logger(e->env, to_fmi3(status), category, message);
}

/* FMI 3.0 has no memory callbacks: the FMU allocates with the C library. */
static void *alloc_libc(void *env, size_t n, size_t size) {
    (void)env;
    return calloc(n, size);
}

static void free_libc(void *env, void *p) {
    (void)env;
    free(p);
}

#define INST(c) ((fmu_instance *)(c))

/* A function this FMU does not offer: checks the call sequence for op, logs why, fmi3Error. */
static fmi3Status not_offered(fmi3Instance c, fmu_op op, const char *fn, const char *why) {
    if (!fmu_begin(INST(c), op, fn)) return fmi3Error;
    fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR, "%s: not provided (%s)", fn, why);
    return fmi3Error;
}

/* ---------------------------------------------------------------- general functions */

FMU_EXPORT const char *fmi3GetVersion(void) { return fmi3Version; }

FMU_EXPORT fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t nCategories,
                                          const fmi3String categories[]) {
    return to_fmi3(fmu_set_debug_logging(INST(c), "fmi3SetDebugLogging", loggingOn, nCategories, categories));
}

FMU_EXPORT fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[], size_t nRequiredIntermediateVariables,
    fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
    fmi3IntermediateUpdateCallback intermediateUpdate) {
    fmi3_env env;
    fmu_callbacks cb;
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed; /* the FMU never returns early: allowed or not, nothing changes */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* providesIntermediateUpdate="false": never called */
    env.logger = logMessage;
    env.env = instanceEnvironment;
    cb.log = log_fmi3;
    cb.alloc = alloc_libc;
    cb.free = free_libc;
    cb.env = &env;
    if (instanceName != NULL && instanceName[0] != '\0') {
        if (eventModeUsed) {
            fmu_log_callbacks(&cb, instanceName, FMU_LOGSTATUSERROR, FMU_ERROR,
                              "fmi3InstantiateCoSimulation: eventModeUsed refused (hasEventMode=\"false\": %s has no events)",
                              FMU_MODEL.model_identifier);
            return NULL;
        }
        if (nRequiredIntermediateVariables > 0) {
            fmu_log_callbacks(&cb, instanceName, FMU_LOGSTATUSERROR, FMU_ERROR,
                              "fmi3InstantiateCoSimulation: %zu intermediate variables required, but %s has none",
                              nRequiredIntermediateVariables, FMU_MODEL.model_identifier);
            return NULL;
        }
    }
    return fmu_instantiate(&FMU_MODEL, &cb, sizeof env, "fmi3InstantiateCoSimulation", instanceName,
                           instantiationToken, loggingOn);
}

FMU_EXPORT void fmi3FreeInstance(fmi3Instance c) { fmu_free_instance(INST(c), "fmi3FreeInstance"); }

FMU_EXPORT fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                                  fmi3Float64 startTime, fmi3Boolean stopTimeDefined,
                                                  fmi3Float64 stopTime) {
    static const char fn[] = "fmi3EnterInitializationMode";
    fmu_status s;
    (void)toleranceDefined;
    (void)tolerance;
    /* the experiment's times are checked (in the instantiated mode only) before the mode changes:
     * a refused call changes nothing */
    s = fmu_setup_experiment(INST(c), fn, startTime, stopTimeDefined, stopTime);
    if (s != FMU_OK) return to_fmi3(s);
    return to_fmi3(fmu_enter_initialization(INST(c), fn));
}

FMU_EXPORT fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    return to_fmi3(fmu_exit_initialization(INST(c), "fmi3ExitInitializationMode"));
}

FMU_EXPORT fmi3Status fmi3EnterEventMode(fmi3Instance c) {
    return not_offered(c, FMU_OP_GET_STATUS, "fmi3EnterEventMode", "hasEventMode=\"false\"");
}

FMU_EXPORT fmi3Status fmi3Terminate(fmi3Instance c) { return to_fmi3(fmu_terminate(INST(c), "fmi3Terminate")); }

FMU_EXPORT fmi3Status fmi3Reset(fmi3Instance c) { return to_fmi3(fmu_reset(INST(c), "fmi3Reset")); }

/* ---------------------------------------------------------------- variable access
 * Every variable is a scalar Float64 (FMI 3.0 arrays would give q one value reference; the
 * scalars keep the FMI 2.0 FMU's names and value references). nValues must equal nValueReferences. */

static int scalar_counts(fmi3Instance c, const char *fn, size_t nvr, size_t nvalues) {
    if (nvr == nvalues) return 1;
    fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR,
            "%s: nValues %zu != nValueReferences %zu (every variable is a scalar)", fn, nvalues, nvr);
    return 0;
}

FMU_EXPORT fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                                     size_t nValues) {
    if (INST(c) != NULL && INST(c)->mode != FMU_MODE_CONFIGURATION && !scalar_counts(c, "fmi3GetFloat64", nvr, nValues))
        return fmi3Error;
    return to_fmi3(fmu_get_real(INST(c), "fmi3GetFloat64", vr, nvr, values));
}

FMU_EXPORT fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                     const fmi3Float64 values[], size_t nValues) {
    if (INST(c) != NULL && INST(c)->mode != FMU_MODE_CONFIGURATION && !scalar_counts(c, "fmi3SetFloat64", nvr, nValues))
        return fmi3Error;
    return to_fmi3(fmu_set_real(INST(c), "fmi3SetFloat64", vr, nvr, values));
}

/* the types the models have no variable of: OK for none, else an error naming the type */
#define NO_VARS_GET(NAME, TYPE, T)                                                                          \
    FMU_EXPORT fmi3Status fmi3Get##NAME(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, T values[], \
                                        size_t nValues) {                                                  \
        (void)vr; (void)values; (void)nValues;                                                             \
        return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3Get" #NAME, TYPE, nvr));         \
    }
#define NO_VARS_SET(NAME, TYPE, T)                                                                          \
    FMU_EXPORT fmi3Status fmi3Set##NAME(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,         \
                                        const T values[], size_t nValues) {                                \
        (void)vr; (void)values; (void)nValues;                                                             \
        return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3Set" #NAME, TYPE, nvr));         \
    }
#define NO_VARS(NAME, TYPE, T) NO_VARS_GET(NAME, TYPE, T) NO_VARS_SET(NAME, TYPE, T)

NO_VARS(Float32, "Float32", fmi3Float32)
NO_VARS(Int8, "Int8", fmi3Int8)
NO_VARS(UInt8, "UInt8", fmi3UInt8)
NO_VARS(Int16, "Int16", fmi3Int16)
NO_VARS(UInt16, "UInt16", fmi3UInt16)
NO_VARS(Int32, "Int32", fmi3Int32)
NO_VARS(UInt32, "UInt32", fmi3UInt32)
NO_VARS(Int64, "Int64", fmi3Int64)
NO_VARS(UInt64, "UInt64", fmi3UInt64)
NO_VARS(Boolean, "Boolean", fmi3Boolean)
NO_VARS(String, "String", fmi3String)

FMU_EXPORT fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, size_t valueSizes[],
                                    fmi3Binary values[], size_t nValues) {
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3GetBinary", "Binary", nvr));
}

FMU_EXPORT fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                    const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3SetBinary", "Binary", nvr));
}

FMU_EXPORT fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[]) {
    (void)vr; (void)values;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3GetClock", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                   const fmi3Clock values[]) {
    (void)vr; (void)values;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3SetClock", "Clock", nvr));
}

/* ---------------------------------------------------------------- dependencies, configuration */

FMU_EXPORT fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference vr, size_t *n) {
    (void)vr; (void)n;
    return not_offered(c, FMU_OP_GET_VALUES, "fmi3GetNumberOfVariableDependencies",
                       "providesPerElementDependencies=\"false\"");
}

FMU_EXPORT fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dependent,
                                                  size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                                  size_t elementIndicesOfIndependents[],
                                                  fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    return not_offered(c, FMU_OP_GET_VALUES, "fmi3GetVariableDependencies", "providesPerElementDependencies=\"false\"");
}

FMU_EXPORT fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) {
    return to_fmi3(fmu_enter_configuration(INST(c), "fmi3EnterConfigurationMode"));
}

FMU_EXPORT fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) {
    return to_fmi3(fmu_exit_configuration(INST(c), "fmi3ExitConfigurationMode"));
}

/* ---------------------------------------------------------------- FMU state */

FMU_EXPORT fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *FMUState) {
    return to_fmi3(fmu_get_state(INST(c), "fmi3GetFMUState", FMUState));
}

FMU_EXPORT fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState FMUState) {
    return to_fmi3(fmu_set_state(INST(c), "fmi3SetFMUState", FMUState));
}

FMU_EXPORT fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *FMUState) {
    return to_fmi3(fmu_free_state(INST(c), "fmi3FreeFMUState", FMUState));
}

FMU_EXPORT fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState FMUState, size_t *size) {
    return to_fmi3(fmu_serialized_state_size(INST(c), "fmi3SerializedFMUStateSize", FMUState, size));
}

FMU_EXPORT fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                            size_t size) {
    return to_fmi3(fmu_serialize_state(INST(c), "fmi3SerializeFMUState", FMUState, serializedState, size));
}

FMU_EXPORT fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte serializedState[], size_t size,
                                              fmi3FMUState *FMUState) {
    return to_fmi3(fmu_deserialize_state(INST(c), "fmi3DeserializeFMUState", serializedState, size, FMUState));
}

/* ---------------------------------------------------------------- derivatives */

FMU_EXPORT fmi3Status fmi3GetDirectionalDerivative(fmi3Instance c, const fmi3ValueReference unknowns[],
                                                   size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                                   const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                                   size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return not_offered(c, FMU_OP_GET_DIRECTIONAL_DERIVATIVE, "fmi3GetDirectionalDerivative",
                       "providesDirectionalDerivatives=\"false\"");
}

FMU_EXPORT fmi3Status fmi3GetAdjointDerivative(fmi3Instance c, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                               const fmi3ValueReference knowns[], size_t nKnowns,
                                               const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                               size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return not_offered(c, FMU_OP_GET_DIRECTIONAL_DERIVATIVE, "fmi3GetAdjointDerivative",
                       "providesAdjointDerivatives=\"false\"");
}

FMU_EXPORT fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                               const fmi3Int32 order[], fmi3Float64 values[], size_t nValues) {
    (void)vr; (void)order; (void)values; (void)nValues;
    if (!fmu_begin(INST(c), FMU_OP_GET_OUTPUT_DERIVATIVES, "fmi3GetOutputDerivatives")) return fmi3Error;
    if (nvr == 0) return fmi3OK;
    fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR, "fmi3GetOutputDerivatives: not provided (maxOutputDerivativeOrder=0)");
    return fmi3Error;
}

/* ---------------------------------------------------------------- clocks and discrete states: none */

FMU_EXPORT fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                             fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)intervals; (void)qualifiers;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3GetIntervalDecimal", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                              fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                              fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)counters; (void)resolutions; (void)qualifiers;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3GetIntervalFraction", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                          fmi3Float64 shifts[]) {
    (void)vr; (void)shifts;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3GetShiftDecimal", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                           fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr; (void)counters; (void)resolutions;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_GET_VALUES, "fmi3GetShiftFraction", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                             const fmi3Float64 intervals[]) {
    (void)vr; (void)intervals;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3SetIntervalDecimal", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                              const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)counters; (void)resolutions;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3SetIntervalFraction", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                          const fmi3Float64 shifts[]) {
    (void)vr; (void)shifts;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3SetShiftDecimal", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                           const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)counters; (void)resolutions;
    return to_fmi3(fmu_no_such_vars(INST(c), FMU_OP_SET_VALUES, "fmi3SetShiftFraction", "Clock", nvr));
}

FMU_EXPORT fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) {
    return not_offered(c, FMU_OP_GET_STATUS, "fmi3EvaluateDiscreteStates", "providesEvaluateDiscreteStates=\"false\"");
}

FMU_EXPORT fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *discreteStatesNeedUpdate,
                                               fmi3Boolean *terminateSimulation,
                                               fmi3Boolean *nominalsOfContinuousStatesChanged,
                                               fmi3Boolean *valuesOfContinuousStatesChanged,
                                               fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    return not_offered(c, FMU_OP_GET_STATUS, "fmi3UpdateDiscreteStates", "hasEventMode=\"false\"");
}

/* ---------------------------------------------------------------- co-simulation */

FMU_EXPORT fmi3Status fmi3EnterStepMode(fmi3Instance c) {
    /* only from event mode, which this FMU never enters */
    return not_offered(c, FMU_OP_GET_STATUS, "fmi3EnterStepMode", "hasEventMode=\"false\": step mode follows initialisation");
}

FMU_EXPORT fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint,
                                 fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                 fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                                 fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    fmu_status s;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (eventHandlingNeeded == NULL || terminateSimulation == NULL || earlyReturn == NULL ||
        lastSuccessfulTime == NULL) {
        if (!fmu_begin(INST(c), FMU_OP_DO_STEP, "fmi3DoStep")) return fmi3Error;
        fmu_log(INST(c), FMU_LOGSTATUSERROR, FMU_ERROR, "fmi3DoStep: an out-argument is NULL");
        return fmi3Error;
    }
    s = fmu_do_step(INST(c), "fmi3DoStep", currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    if (INST(c) != NULL) *lastSuccessfulTime = INST(c)->last_successful_time;
    return to_fmi3(s);
}

/* ---------------------------------------------------------------- other interface types
 * fmi3Functions.h declares every function of every interface type and importers bind them all
 * (fmpy's FMU3Slave does, like the Reference FMUs export them all): they are exported, and refuse.
 * A model-exchange or scheduled-execution instance is never created, so with a co-simulation
 * instance each of these is an error. */

static fmi3Instance refuse_interface(fmi3String instanceName, fmi3InstanceEnvironment env_, fmi3LogMessageCallback logMessage,
                                     const char *fn) {
    fmi3_env env;
    fmu_callbacks cb;
    env.logger = logMessage;
    env.env = env_;
    cb.log = log_fmi3;
    cb.alloc = alloc_libc;
    cb.free = free_libc;
    cb.env = &env;
    fmu_log_callbacks(&cb, instanceName != NULL ? instanceName : "", FMU_LOGSTATUSERROR, FMU_ERROR,
                      "%s: %s is a co-simulation FMU only", fn, FMU_MODEL.model_identifier);
    return NULL;
}

FMU_EXPORT fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                                     fmi3String resourcePath, fmi3Boolean visible,
                                                     fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                                     fmi3LogMessageCallback logMessage) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    return refuse_interface(instanceName, instanceEnvironment, logMessage, "fmi3InstantiateModelExchange");
}

FMU_EXPORT fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
    fmi3ClockUpdateCallback clockUpdate, fmi3LockPreemptionCallback lockPreemption,
    fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn; (void)clockUpdate;
    (void)lockPreemption; (void)unlockPreemption;
    return refuse_interface(instanceName, instanceEnvironment, logMessage, "fmi3InstantiateScheduledExecution");
}

#define ME_ONLY(fn) not_offered(c, FMU_OP_GET_STATUS, fn, "a model-exchange function; this is a co-simulation instance")

FMU_EXPORT fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) { return ME_ONLY("fmi3EnterContinuousTimeMode"); }

FMU_EXPORT fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                                  fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return ME_ONLY("fmi3CompletedIntegratorStep");
}

FMU_EXPORT fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 time) {
    (void)time;
    return ME_ONLY("fmi3SetTime");
}

FMU_EXPORT fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 continuousStates[],
                                              size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates;
    return ME_ONLY("fmi3SetContinuousStates");
}

FMU_EXPORT fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 derivatives[],
                                                        size_t nContinuousStates) {
    (void)derivatives; (void)nContinuousStates;
    return ME_ONLY("fmi3GetContinuousStateDerivatives");
}

FMU_EXPORT fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators; (void)nEventIndicators;
    return ME_ONLY("fmi3GetEventIndicators");
}

FMU_EXPORT fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates;
    return ME_ONLY("fmi3GetContinuousStates");
}

FMU_EXPORT fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 nominals[],
                                                        size_t nContinuousStates) {
    (void)nominals; (void)nContinuousStates;
    return ME_ONLY("fmi3GetNominalsOfContinuousStates");
}

FMU_EXPORT fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *nEventIndicators) {
    (void)nEventIndicators;
    return ME_ONLY("fmi3GetNumberOfEventIndicators");
}

FMU_EXPORT fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *nContinuousStates) {
    (void)nContinuousStates;
    return ME_ONLY("fmi3GetNumberOfContinuousStates");
}

FMU_EXPORT fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clockReference,
                                                 fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return not_offered(c, FMU_OP_GET_STATUS, "fmi3ActivateModelPartition",
                       "a scheduled-execution function; this is a co-simulation instance");
}
