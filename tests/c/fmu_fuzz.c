/* Hostile-caller driver for the project's FMI 2.0 co-simulation FMUs.
 *
 * Built with gcc -std=c99 -Wall -Wextra -Werror -fsanitize=address,undefined (tests/test_sanitizers.py)
 * against the sanitizer builds of the FMUs, it dlopens one FMU's shared library (and optionally the
 * other FMU's, for cross-FMU state handles and interleaving), resolves every fmi2* co-simulation
 * function with dlsym and reads nothing from modelDescription.xml: the GUID and the variable table
 * come from a small text file ("meta") that the Python side writes from the generated <id>_vars.h:
 *
 *     so <path of the .so>           id <modelIdentifier>       guid <GUID>     nvars <n>
 *     var <name> <PARAMETER|CALCULATEDPARAMETER|INPUT|OUTPUT|LOCAL> <FIXED|TUNABLE|CONTINUOUS>
 *         <start> <min> <max> <positive 0|1>                    (one line per value reference)
 *
 * Every call goes through a wrapper that keeps a shadow of the FMI 2.0 co-simulation state machine
 * (section 4.2.4 of the standard: mode, time, the values of parameters and inputs) and checks the
 * returned status against it: an illegal call (wrong mode, NULL array with nvr > 0, unknown value
 * reference, refused value, bad step, foreign or corrupted FMU state, ...) must give fmi2Error and
 * leave the instance as it was; a legal call must succeed (or, where the model itself may fail --
 * initialisation, a step, output evaluation -- fail with fmi2Error and the documented transition:
 * a failed step leaves the instance in error, or usable at the same time when the model refused
 * it before any work; the driver finds out which and holds the FMU to it). A state the FMU saved
 * must be one it restores and serializes; a step must never take the time to a non-finite value.
 * Every fmi2Error must come with an error message through the logger and no fmi2OK with one. The
 * logger checks that each message is printf-safe (the FMU passes no variadic arguments, so the only
 * conversion allowed is "%%"), formats it with vsnprintf, and checks category, instance name and
 * componentEnvironment. After every operation the driver probes the touched instance with
 * fmi2GetReal of every variable (finite values outside the error state -- no garbage outputs;
 * parameters and inputs equal to the last accepted values) and
 * fmi2GetRealStatus(fmi2LastSuccessfulTime) (equal to the shadow time).
 *
 * One case (seeded; case k of seed s is reproducible alone with --seed s --case k) is:
 *   1. a legal sequence S (setup, parameters near their start values, init, inputs, steps of
 *      random h) on a fresh instance A, recording every status and every variable;
 *   2. 20..100 random operations on a pool of instances of both FMUs (A included), among them
 *      steps along the legal path with legal but extreme values (range ends, near-underflow
 *      positives) that drive instances into every mode; instantiate with right/wrong/NULL GUID,
 *      model-exchange or invalid type, NULL callbacks, NULL logger or memory functions, NULL or hostile
 *      instance name; setup/enter/exit/terminate/reset in any mode; Set/GetReal with valid and
 *      invalid value references, NULL arrays and NaN, +-inf, huge, negative, denormal values; doStep
 *      with matching and wrong t, h = 0, < 0, NaN, inf, huge, tiny; SetDebugLogging with valid,
 *      unknown and NULL categories; Get/Set/Free FMU state (also freeing twice through the same
 *      variable, a foreign handle and a state of the OTHER FMU), serialize with exact, oversize,
 *      undersize and NULL buffers, deserialize correct, truncated, oversize, bit-flipped,
 *      tampered with a recomputed checksum (plausible tampered states are then restored and fuzzed
 *      on) and the other FMU's bytes, into new, existing, foreign and other-FMU handles;
 *      Integer/Boolean/String access with nvr 0 and > 0, the status and derivative functions,
 *      fmi2CancelStep, NULL instances;
 *   3. fmi2Reset(A) from whatever mode the fuzzing left it in, then S again: bitwise the same record;
 *   4. S on a fresh instance: bitwise the same record;
 *   5. two instances of this FMU (different sequences) and one of the other FMU stepped
 *      interleaved: each bitwise equal to the same sequence run alone;
 *   6. S interrupted at step k by fmi2GetFMUstate + serialize, run on, fmi2SetFMUstate, run the tail
 *      again; and the serialized bytes deserialized into a fresh instance, run the tail: the tail
 *      bitwise equal to the record of 1.
 *
 * Other modes: --refusals (fmi2Instantiate refuses wrong GUIDs, model exchange, NULL callbacks,
 * NULL name), --leak N (N instantiate/setup/init/step/state/free cycles per FMU plus the error paths;
 * LeakSanitizer reports at exit), --canary asan|ubsan|leak (a deliberate bug in the driver itself,
 * to prove that the sanitizers report in this environment).
 *
 * Usage: fmu_fuzz [--cases N] [--seed S] [--case K] [--ops N] [--verbose] primary.meta [other.meta]
 *        fmu_fuzz --refusals|--leak N primary.meta [other.meta]
 *        fmu_fuzz --canary asan|ubsan|leak
 * Exit status 0 only when every check held; the last line of stdout is a one-line summary
 * "<mode> <id>: N passed, M failed ...". */
#define _POSIX_C_SOURCE 200809L

#include <dlfcn.h>
#include <float.h>
#include <inttypes.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2FunctionTypes.h"
#include "fmu_log_categories.h"

/* ------------------------------------------------------------------------------------------- */
/* random numbers (splitmix64: tiny, good enough, reproducible everywhere)                      */

typedef struct {
    uint64_t s;
} rng_t;

static uint64_t rnext(rng_t *r) {
    uint64_t z = (r->s += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}
static uint32_t rbelow(rng_t *r, uint32_t n) { return n == 0 ? 0 : (uint32_t)(rnext(r) % n); }
static double runif(rng_t *r) { return (double)(rnext(r) >> 11) * (1.0 / 9007199254740992.0); }
static double rrange(rng_t *r, double a, double b) { return a + (b - a) * runif(r); }
static int rchance(rng_t *r, double p) { return runif(r) < p; }
static double rlog(rng_t *r, double lo, double hi) { return exp(rrange(r, log(lo), log(hi))); }

/* ------------------------------------------------------------------------------------------- */
/* failures                                                                                     */

static struct {
    uint64_t seed;
    long case_no;
    long op_no;
    const char *op;
    long case_failures;
    long printed;
    long calls;
    int verbose;
} G = {1, -1, 0, "setup", 0, 0, 0, 0};

#define MAX_PRINTED 40

static void failf(const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 1, 2)))
#endif
    ;
static void failf(const char *fmt, ...) {
    va_list ap;
    G.case_failures++;
    if (G.printed++ >= MAX_PRINTED) return;
    fprintf(stderr, "FAIL seed %" PRIu64 " case %ld op %ld (%s): ", G.seed, G.case_no, G.op_no, G.op);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
}

static void fatal(const char *fmt, ...) {
    va_list ap;
    fprintf(stderr, "fmu_fuzz: ");
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
    exit(2);
}

static void *xcalloc(size_t n, size_t size) {
    void *p = calloc(n ? n : 1, size ? size : 1);
    if (p == NULL) fatal("out of memory");
    return p;
}

/* ------------------------------------------------------------------------------------------- */
/* the FMU library and its variable table                                                      */

enum { CAU_PARAMETER, CAU_CALCULATED, CAU_INPUT, CAU_OUTPUT, CAU_LOCAL };
enum { VAR_FIXED, VAR_TUNABLE, VAR_CONTINUOUS };

typedef struct {
    char name[128];
    int causality, variability, positive;
    double start, min, max;
} var_t;

#define FMI2_FUNCTIONS(X)                                                                        \
    X(GetTypesPlatform) X(GetVersion) X(SetDebugLogging) X(Instantiate) X(FreeInstance)          \
    X(SetupExperiment) X(EnterInitializationMode) X(ExitInitializationMode) X(Terminate) X(Reset) \
    X(GetReal) X(GetInteger) X(GetBoolean) X(GetString) X(SetReal) X(SetInteger) X(SetBoolean)   \
    X(SetString) X(GetFMUstate) X(SetFMUstate) X(FreeFMUstate) X(SerializedFMUstateSize)         \
    X(SerializeFMUstate) X(DeSerializeFMUstate) X(GetDirectionalDerivative)                      \
    X(SetRealInputDerivatives) X(GetRealOutputDerivatives) X(DoStep) X(CancelStep) X(GetStatus)  \
    X(GetRealStatus) X(GetIntegerStatus) X(GetBooleanStatus) X(GetStringStatus)

typedef struct {
    char so[4096], id[128], guid[256];
    size_t n;
    var_t *v;
    void *dl;
#define FIELD(name) fmi2##name##TYPE *name;
    FMI2_FUNCTIONS(FIELD)
#undef FIELD
    fmi2ValueReference *all, *settable, *inputs, *params;
    size_t n_settable, n_inputs, n_params;
    size_t ser_size;   /* serialized state size, 0 until first asked */
    int layout;        /* serialized layout understood (tamper tests): -1 unknown, 0 no, 1 yes */
    size_t n_states;
} lib_t;

static int parse_word(const char *w, const char *const *names, int n) {
    for (int i = 0; i < n; i++)
        if (strcmp(w, names[i]) == 0) return i;
    return -1;
}

/* strncpy that always terminates (and that -Wformat-truncation does not second-guess) */
static void copy_str(char *dst, size_t cap, const char *src) {
    size_t n = strlen(src);
    if (n >= cap) n = cap - 1;
    memcpy(dst, src, n);
    dst[n] = '\0';
}

static void chomp(char *s) {
    size_t n = strlen(s);
    while (n > 0 && (s[n - 1] == '\n' || s[n - 1] == '\r')) s[--n] = '\0';
}

static lib_t *load_lib(const char *meta) {
    static const char *const CAUS[] = {"PARAMETER", "CALCULATEDPARAMETER", "INPUT", "OUTPUT", "LOCAL"};
    static const char *const VARS[] = {"FIXED", "TUNABLE", "CONTINUOUS"};
    char line[8192];
    size_t k = 0;
    lib_t *L = (lib_t *)xcalloc(1, sizeof *L);
    FILE *f = fopen(meta, "r");
    if (f == NULL) fatal("cannot open %s", meta);
    L->layout = -1;
    while (fgets(line, sizeof line, f) != NULL) {
        chomp(line);
        if (strncmp(line, "so ", 3) == 0) {
            copy_str(L->so, sizeof L->so, line + 3);
        } else if (strncmp(line, "id ", 3) == 0) {
            copy_str(L->id, sizeof L->id, line + 3);
        } else if (strncmp(line, "guid ", 5) == 0) {
            copy_str(L->guid, sizeof L->guid, line + 5);
        } else if (strncmp(line, "nvars ", 6) == 0) {
            L->n = (size_t)strtoul(line + 6, NULL, 10);
            L->v = (var_t *)xcalloc(L->n, sizeof(var_t));
        } else if (strncmp(line, "var ", 4) == 0) {
            char name[128], cau[64], var[64], s0[64], s1[64], s2[64];
            int pos;
            var_t *v;
            if (L->v == NULL || k >= L->n) fatal("%s: more var lines than nvars", meta);
            if (sscanf(line + 4, "%127s %63s %63s %63s %63s %63s %d", name, cau, var, s0, s1, s2, &pos) != 7)
                fatal("%s: bad line: %s", meta, line);
            v = &L->v[k++];
            snprintf(v->name, sizeof v->name, "%s", name);
            v->causality = parse_word(cau, CAUS, 5);
            v->variability = parse_word(var, VARS, 3);
            if (v->causality < 0 || v->variability < 0) fatal("%s: bad causality/variability: %s", meta, line);
            v->start = strtod(s0, NULL);
            v->min = strtod(s1, NULL);
            v->max = strtod(s2, NULL);
            v->positive = pos != 0;
        }
    }
    fclose(f);
    if (L->so[0] == '\0' || L->guid[0] == '\0' || L->id[0] == '\0' || L->v == NULL || k != L->n)
        fatal("%s: incomplete meta file (so/id/guid/nvars/var)", meta);
    L->all = (fmi2ValueReference *)xcalloc(L->n, sizeof(fmi2ValueReference));
    L->settable = (fmi2ValueReference *)xcalloc(L->n, sizeof(fmi2ValueReference));
    L->inputs = (fmi2ValueReference *)xcalloc(L->n, sizeof(fmi2ValueReference));
    L->params = (fmi2ValueReference *)xcalloc(L->n, sizeof(fmi2ValueReference));
    for (size_t i = 0; i < L->n; i++) {
        L->all[i] = (fmi2ValueReference)i;
        if (L->v[i].causality == CAU_INPUT) L->inputs[L->n_inputs++] = (fmi2ValueReference)i;
        if (L->v[i].causality == CAU_PARAMETER) L->params[L->n_params++] = (fmi2ValueReference)i;
        if (L->v[i].causality == CAU_INPUT || L->v[i].causality == CAU_PARAMETER)
            L->settable[L->n_settable++] = (fmi2ValueReference)i;
    }
    /* RTLD_LOCAL: the two FMUs export the same fmi2* names; each keeps its own */
    L->dl = dlopen(L->so, RTLD_NOW | RTLD_LOCAL);
    if (L->dl == NULL) fatal("dlopen %s: %s", L->so, dlerror());
#define RESOLVE(name)                                                              \
    L->name = (fmi2##name##TYPE *)dlsym(L->dl, "fmi2" #name);                       \
    if (L->name == NULL) fatal("%s does not export fmi2" #name, L->so);
    FMI2_FUNCTIONS(RESOLVE)
#undef RESOLVE
    return L;
}

static void free_lib(lib_t *L) {
    if (L == NULL) return;
    /* no dlclose: LeakSanitizer needs the library's symbols to report a leak inside it */
    free(L->v);
    free(L->all);
    free(L->settable);
    free(L->inputs);
    free(L->params);
    free(L);
}

/* ------------------------------------------------------------------------------------------- */
/* shadow state machine                                                                         */

enum { M_INST = 1, M_INIT = 2, M_STEP = 4, M_FAILED = 8, M_TERM = 16, M_ERR = 32 };
#define M_ANY (M_INST | M_INIT | M_STEP | M_FAILED | M_TERM | M_ERR)
#define MASK_GETREAL (M_INIT | M_STEP | M_FAILED | M_TERM | M_ERR)
#define MASK_SETREAL (M_INST | M_INIT | M_STEP)
#define MASK_STATUS (M_STEP | M_FAILED | M_TERM)
#define MASK_OUTDER (M_STEP | M_FAILED | M_TERM | M_ERR)

static const char *mode_name(int m) {
    switch (m) {
    case M_INST: return "instantiated";
    case M_INIT: return "initializationMode";
    case M_STEP: return "stepComplete";
    case M_FAILED: return "stepFailed";
    case M_TERM: return "terminated";
    case M_ERR: return "error";
    }
    return "?";
}

#define S_OK (1u << fmi2OK)
#define S_WARN (1u << fmi2Warning)
#define S_DISCARD (1u << fmi2Discard)
#define S_ERR (1u << fmi2Error)
#define S_GOOD (S_OK | S_WARN)

static const char *status_name(fmi2Status s) {
    switch (s) {
    case fmi2OK: return "fmi2OK";
    case fmi2Warning: return "fmi2Warning";
    case fmi2Discard: return "fmi2Discard";
    case fmi2Error: return "fmi2Error";
    case fmi2Fatal: return "fmi2Fatal";
    case fmi2Pending: return "fmi2Pending";
    }
    return "(invalid status)";
}
static int good(fmi2Status s) { return s == fmi2OK || s == fmi2Warning; }

#define LOG_MAGIC 0x4c4f4743u

typedef struct {
    unsigned magic;
    const char *expect_name; /* NULL: do not check the instance name */
    long n_msgs, n_err;
} logctx_t;

typedef struct {
    lib_t *L;
    fmi2Component c;
    fmi2CallbackFunctions cb;
    logctx_t log;
    char name[96];
    int nolog;     /* instantiated without a logger: no message checks */
    int mode;
    double time;
    double *val;   /* shadow values of parameters and inputs (by value reference) */
    int known;     /* val and time are known (not after restoring a tampered state) */
    int protect;   /* the case's instance A: the random phase must not free it */
} inst_t;

/* ------------------------------------------------------------------------------------------- */
/* the logger                                                                                   */

static const char *const CATEGORIES[FMU_N_LOG_CATEGORIES] = FMU_LOG_CATEGORY_NAMES;

/* With no variadic arguments the message is printf-safe only if its one conversion is "%%". */
static int printf_safe(const char *m) {
    for (size_t i = 0; m[i] != '\0'; i++) {
        if (m[i] == '%') {
            if (m[i + 1] != '%') return 0;
            i++;
        }
    }
    return 1;
}

static void logger(fmi2ComponentEnvironment env, fmi2String instanceName, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    logctx_t *lc = (logctx_t *)env;
    char buf[4096];
    int known_cat = 0;
    va_list ap;
    if (lc == NULL || lc->magic != LOG_MAGIC) {
        failf("logger called with a componentEnvironment %p that the driver never gave", env);
        return;
    }
    lc->n_msgs++;
    if (status == fmi2Error || status == fmi2Fatal) lc->n_err++;
    if ((unsigned)status > (unsigned)fmi2Pending) failf("logger: invalid status %d", (int)status);
    if (instanceName == NULL)
        failf("logger: instanceName is NULL");
    else if (lc->expect_name != NULL && strcmp(instanceName, lc->expect_name) != 0)
        failf("logger: instanceName \"%.80s\", the instance is \"%.80s\"", instanceName, lc->expect_name);
    for (int i = 0; category != NULL && i < FMU_N_LOG_CATEGORIES; i++)
        if (strcmp(category, CATEGORIES[i]) == 0) known_cat = 1;
    if (!known_cat) failf("logger: category \"%.80s\" is not a declared log category", category ? category : "(null)");
    if (message == NULL) {
        failf("logger: message is NULL");
        return;
    }
    if (!printf_safe(message)) {
        failf("logger: message is not printf-safe (a '%%' that is not \"%%%%\"): \"%.300s\"", message);
        return;
    }
    va_start(ap, message);
    vsnprintf(buf, sizeof buf, message, ap);
    va_end(ap);
    if (G.verbose) fprintf(stderr, "    [%s|%s|%s] %s\n", instanceName ? instanceName : "(null)",
                           category ? category : "(null)", status_name(status), buf);
}

static void *cb_alloc(size_t n, size_t size) { return calloc(n ? n : 1, size ? size : 1); }
static void cb_free(void *p) { free(p); }

/* ------------------------------------------------------------------------------------------- */
/* checking one call                                                                            */

static void check_call(inst_t *I, fmi2Status st, unsigned allowed, long err0, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 5, 6)))
#endif
    ;
static void check_call(inst_t *I, fmi2Status st, unsigned allowed, long err0, const char *fmt, ...) {
    char what[512];
    va_list ap;
    int bad_status = (unsigned)st > (unsigned)fmi2Pending || ((1u << (unsigned)st) & allowed) == 0;
    int silent_error = st == fmi2Error && I != NULL && !I->nolog && I->log.n_err == err0;
    int noisy_ok = st == fmi2OK && I != NULL && I->log.n_err != err0;
    G.calls++;
    if (!bad_status && !silent_error && !noisy_ok) return;
    va_start(ap, fmt);
    vsnprintf(what, sizeof what, fmt, ap);
    va_end(ap);
    if (bad_status) {
        char exp[128] = "";
        for (int s = fmi2OK; s <= fmi2Pending; s++)
            if (allowed & (1u << s)) {
                strcat(exp, exp[0] ? "|" : "");
                strcat(exp, status_name((fmi2Status)s));
            }
        failf("%s on %s returned %s, expected %s", what, I ? I->L->id : "NULL", status_name(st), exp);
    }
    if (silent_error) failf("%s returned fmi2Error without an error message through the logger", what);
    if (noisy_ok) failf("%s returned fmi2OK but logged an fmi2Error message", what);
}

/* ------------------------------------------------------------------------------------------- */
/* instances                                                                                    */

static void shadow_reset(inst_t *I) {
    I->mode = M_INST;
    I->time = 0.0;
    I->known = 1;
    for (size_t i = 0; i < I->L->n; i++) I->val[i] = I->L->v[i].start;
}

static inst_t *inst_new(lib_t *L, const char *name) {
    inst_t *I = (inst_t *)xcalloc(1, sizeof *I);
    I->L = L;
    I->val = (double *)xcalloc(L->n, sizeof(double));
    snprintf(I->name, sizeof I->name, "%s", name);
    I->log.magic = LOG_MAGIC;
    I->log.expect_name = I->name;
    I->cb.logger = logger;
    I->cb.allocateMemory = cb_alloc;
    I->cb.freeMemory = cb_free;
    I->cb.stepFinished = NULL;
    I->cb.componentEnvironment = &I->log;
    shadow_reset(I);
    return I;
}

static void inst_delete(inst_t *I) {
    if (I == NULL) return;
    I->log.magic = 0;
    free(I->val);
    free(I);
}

/* fmi2Instantiate with good arguments: the instance, or NULL after a failure report */
static inst_t *instantiate_ok(lib_t *L, const char *name, int logging_on) {
    inst_t *I = inst_new(L, name);
    long e0 = I->log.n_err;
    I->c = L->Instantiate(I->name, fmi2CoSimulation, L->guid, "file:///nonexistent/resources", &I->cb,
                          fmi2False, logging_on ? fmi2True : fmi2False);
    G.calls++;
    if (I->c == NULL) {
        failf("fmi2Instantiate(\"%s\") with the right GUID returned NULL", name);
        inst_delete(I);
        return NULL;
    }
    if (I->log.n_err != e0) failf("fmi2Instantiate(\"%s\") succeeded but logged an error", name);
    return I;
}

static void free_instance(inst_t *I) {
    if (I == NULL) return;
    if (I->c != NULL) I->L->FreeInstance(I->c);
    G.calls++;
    inst_delete(I);
}

/* ------------------------------------------------------------------------------------------- */
/* wrappers: expectation from the shadow, call, check, shadow update                            */

static int settable_now(const lib_t *L, int mode, fmi2ValueReference vr, double x) {
    const var_t *v = &L->v[vr];
    if (v->causality != CAU_PARAMETER && v->causality != CAU_INPUT) return 0;
    if (v->causality == CAU_PARAMETER && v->variability == VAR_FIXED && !(mode & (M_INST | M_INIT))) return 0;
    if (!isfinite(x)) return 0;
    if (v->positive && !(x > 0.0)) return 0;
    if (x < v->min || x > v->max) return 0;
    return 1;
}

static fmi2Status w_setup(inst_t *I, int tol_def, double tol, double start, int stop_def, double stop) {
    int legal = I->mode == M_INST;
    int args = isfinite(start) && (!stop_def || (isfinite(stop) && stop >= start));
    int tol_odd = tol_def && !(isfinite(tol) && tol > 0.0);
    unsigned exp = !legal || !args ? S_ERR : tol_odd ? (S_GOOD | S_ERR) : S_GOOD;
    long e0 = I->log.n_err;
    fmi2Status st = I->L->SetupExperiment(I->c, tol_def ? fmi2True : fmi2False, tol, start,
                                          stop_def ? fmi2True : fmi2False, stop);
    check_call(I, st, exp, e0, "fmi2SetupExperiment(tol %d %g, start %g, stop %d %g) in %s", tol_def, tol, start,
               stop_def, stop, mode_name(I->mode));
    if (legal && args && good(st)) I->time = start;
    return st;
}

static fmi2Status w_enter(inst_t *I) {
    int legal = I->mode == M_INST;
    long e0 = I->log.n_err;
    fmi2Status st = I->L->EnterInitializationMode(I->c);
    check_call(I, st, legal ? S_GOOD : S_ERR, e0, "fmi2EnterInitializationMode in %s", mode_name(I->mode));
    if (legal && good(st)) I->mode = M_INIT;
    return st;
}

static fmi2Status w_exit(inst_t *I) {
    int legal = I->mode == M_INIT;
    long e0 = I->log.n_err;
    fmi2Status st = I->L->ExitInitializationMode(I->c);
    check_call(I, st, legal ? (S_GOOD | S_ERR) : S_ERR, e0, "fmi2ExitInitializationMode in %s", mode_name(I->mode));
    if (legal) I->mode = good(st) ? M_STEP : M_ERR;
    return st;
}

static fmi2Status w_terminate(inst_t *I) {
    int legal = (I->mode & (M_STEP | M_FAILED)) != 0;
    long e0 = I->log.n_err;
    fmi2Status st = I->L->Terminate(I->c);
    check_call(I, st, legal ? S_GOOD : S_ERR, e0, "fmi2Terminate in %s", mode_name(I->mode));
    if (legal && good(st)) I->mode = M_TERM;
    return st;
}

static fmi2Status w_reset(inst_t *I) {
    long e0 = I->log.n_err;
    fmi2Status st = I->L->Reset(I->c);
    check_call(I, st, S_GOOD, e0, "fmi2Reset in %s", mode_name(I->mode));
    if (good(st)) shadow_reset(I);
    return st;
}

static fmi2Status w_setreal(inst_t *I, const fmi2ValueReference *vr, size_t n, const double *val) {
    const lib_t *L = I->L;
    int ok = (I->mode & MASK_SETREAL) != 0;
    long e0 = I->log.n_err;
    fmi2Status st;
    if (ok && n > 0) {
        if (vr == NULL || val == NULL) ok = 0;
        for (size_t i = 0; ok && i < n; i++)
            if (vr[i] >= L->n || !settable_now(L, I->mode, vr[i], val[i])) ok = 0;
    }
    st = L->SetReal(I->c, vr, n, val);
    check_call(I, st, ok ? S_GOOD : S_ERR, e0, "fmi2SetReal(nvr %zu%s%s, vr[0] %u = %g) in %s", n,
               vr ? "" : ", vr NULL", val ? "" : ", value NULL", vr && n ? (unsigned)vr[0] : 0u,
               val && n ? val[0] : 0.0, mode_name(I->mode));
    if (ok && good(st))
        for (size_t i = 0; i < n; i++) I->val[vr[i]] = val[i];
    return st;
}

static void check_values(inst_t *I, const fmi2ValueReference *vr, size_t n, const double *out) {
    const lib_t *L = I->L;
    for (size_t i = 0; i < n; i++) {
        const var_t *v = &L->v[vr[i]];
        /* in error mode the values are for diagnosis: what made the FMU fail may be there */
        if (!isfinite(out[i]) && I->mode != M_ERR)
            failf("fmi2GetReal in %s: %s = %g is not finite (garbage output)", mode_name(I->mode), v->name, out[i]);
        if (I->known && (v->causality == CAU_PARAMETER || v->causality == CAU_INPUT) && !(out[i] == I->val[vr[i]]))
            failf("fmi2GetReal in %s: %s = %.17g, but the last accepted value is %.17g", mode_name(I->mode), v->name,
                  out[i], I->val[vr[i]]);
    }
}

static fmi2Status w_getreal(inst_t *I, const fmi2ValueReference *vr, size_t n, double *out) {
    const lib_t *L = I->L;
    int legal = (I->mode & MASK_GETREAL) != 0, args = 1;
    long e0 = I->log.n_err;
    fmi2Status st;
    if (n > 0 && (vr == NULL || out == NULL)) args = 0;
    for (size_t i = 0; args && i < n; i++)
        if (vr[i] >= L->n) args = 0;
    /* a legal read may fail only when the model cannot evaluate its outputs (logged) */
    st = L->GetReal(I->c, vr, n, out);
    check_call(I, st, legal && args ? (S_GOOD | S_ERR) : S_ERR, e0, "fmi2GetReal(nvr %zu%s%s) in %s", n,
               vr ? "" : ", vr NULL", out ? "" : ", value NULL", mode_name(I->mode));
    if (legal && args && good(st)) check_values(I, vr, n, out);
    return st;
}

/* A step with valid arguments that fails puts the FMU in the error state, or -- when the model
 * refused the step before doing any work (fmu_instance.h, FMU_STEP_REFUSED) -- leaves it in
 * stepComplete at the same time. Which one: fmi2GetRealStatus is legal in stepComplete only.
 * Every later call is then checked against the mode found here. */
static void resolve_failed_step(inst_t *I) {
    double t = NAN;
    fmi2Status st = I->L->GetRealStatus(I->c, fmi2LastSuccessfulTime, &t);
    G.calls++;
    if (st == fmi2OK) {
        if (!(t == I->time))
            failf("fmi2DoStep failed and left the instance usable, but moved its time from %.17g to %.17g", I->time, t);
    } else if (st == fmi2Error) {
        I->mode = M_ERR;
    } else {
        failf("after a failed fmi2DoStep, fmi2GetRealStatus returned %s", status_name(st));
        I->mode = M_ERR;
    }
}

static fmi2Status w_dostep(inst_t *I, double t, double h, int noset) {
    int legal = I->mode == M_STEP;
    int t_ok = isfinite(t) && fabs(t - I->time) <= 1e-9 * fmax(1.0, fabs(I->time));
    int h_ok = isfinite(h) && h > 0.0 && isfinite(t + h); /* the end of the step must be a time too */
    unsigned exp = legal && t_ok && h_ok ? (S_GOOD | S_ERR | S_DISCARD) : S_ERR;
    long e0 = I->log.n_err;
    fmi2Status st = I->L->DoStep(I->c, t, h, noset ? fmi2True : fmi2False);
    check_call(I, st, exp, e0, "fmi2DoStep(t %.17g, h %.17g) at shadow time %.17g in %s", t, h, I->time,
               mode_name(I->mode));
    if (legal && t_ok && h_ok) {
        if (good(st))
            I->time = t + h;
        else if (st == fmi2Discard)
            I->mode = M_FAILED;
        else
            resolve_failed_step(I);
    }
    return st;
}

static fmi2Status w_debuglog(inst_t *I, int on, size_t n, const fmi2String *cats) {
    int valid = n == 0 || cats != NULL;
    long e0 = I->log.n_err;
    fmi2Status st;
    for (size_t k = 0; valid && k < n; k++) {
        int found = 0;
        for (int j = 0; cats[k] != NULL && j < FMU_N_LOG_CATEGORIES; j++)
            if (strcmp(cats[k], CATEGORIES[j]) == 0) found = 1;
        if (!found) valid = 0;
    }
    st = I->L->SetDebugLogging(I->c, on ? fmi2True : fmi2False, n, cats);
    check_call(I, st, valid ? S_GOOD : S_ERR, e0, "fmi2SetDebugLogging(on %d, n %zu%s, first \"%s\") in %s", on, n,
               cats ? "" : ", categories NULL", cats && n && cats[0] ? cats[0] : "(null)", mode_name(I->mode));
    return st;
}

static fmi2Status w_realstatus(inst_t *I, fmi2StatusKind kind, double *value) {
    int legal = (I->mode & MASK_STATUS) != 0;
    long e0 = I->log.n_err;
    double before = value ? *value : 0.0;
    unsigned exp = !legal ? S_ERR : (kind == fmi2LastSuccessfulTime && value != NULL) ? S_OK : (S_DISCARD | S_ERR);
    fmi2Status st = I->L->GetRealStatus(I->c, kind, value);
    check_call(I, st, exp, e0, "fmi2GetRealStatus(kind %d%s) in %s", (int)kind, value ? "" : ", value NULL",
               mode_name(I->mode));
    if (legal && st == fmi2OK && kind == fmi2LastSuccessfulTime && value != NULL && I->known && !(*value == I->time))
        failf("fmi2GetRealStatus(fmi2LastSuccessfulTime) = %.17g, the shadow time is %.17g", *value, I->time);
    if (st != fmi2OK && value != NULL && memcmp(&before, value, sizeof before) != 0)
        failf("fmi2GetRealStatus returned %s but wrote its output", status_name(st));
    return st;
}

static void probe(inst_t *I);

/* ------------------------------------------------------------------------------------------- */
/* FMU states, serialized blobs                                                                 */

typedef struct {
    int mode;
    double time;
    double *val;
    int known;
} snap_t;

typedef struct {
    lib_t *L;
    fmi2FMUstate s;
    snap_t snap;
} state_t;

typedef struct {
    lib_t *L;
    unsigned char *b;
    size_t n;
    snap_t snap;
} blob_t;

#define MAX_INST 4
#define MAX_STATES 8
#define MAX_BLOBS 6

typedef struct {
    inst_t *inst[MAX_INST];
    int n_inst;
    state_t st[MAX_STATES];
    int n_st;
    blob_t bl[MAX_BLOBS];
    int n_bl;
    lib_t *libs[2];
    int n_libs;
} pool_t;

/* a handle that is neither NULL nor anything an FMU returned (valid memory: only the FMU's
 * checks are tested, not the caller's undefined behaviour) */
static union {
    double align;
    unsigned char b[2048];
} FOREIGN;

static void check_foreign(void) {
    for (size_t i = 0; i < sizeof FOREIGN.b; i++)
        if (FOREIGN.b[i] != 0) {
            failf("the FMU wrote into a foreign (not its own) FMU state handle at byte %zu", i);
            memset(FOREIGN.b, 0, sizeof FOREIGN.b);
            return;
        }
}

static void snap_take(snap_t *s, const inst_t *I) {
    if (s->val == NULL) s->val = (double *)xcalloc(I->L->n, sizeof(double));
    s->mode = I->mode;
    s->time = I->time;
    s->known = I->known;
    memcpy(s->val, I->val, sizeof(double) * I->L->n);
}

static void snap_copy(snap_t *dst, const snap_t *src, size_t n) {
    if (dst->val == NULL) dst->val = (double *)xcalloc(n, sizeof(double));
    dst->mode = src->mode;
    dst->time = src->time;
    dst->known = src->known;
    memcpy(dst->val, src->val, sizeof(double) * n);
}

static void snap_restore(inst_t *I, const snap_t *s) {
    I->mode = s->mode;
    I->time = s->time;
    I->known = s->known;
    memcpy(I->val, s->val, sizeof(double) * I->L->n);
}

static void state_drop(pool_t *P, int k) {
    free(P->st[k].snap.val);
    P->st[k] = P->st[--P->n_st];
    memset(&P->st[P->n_st], 0, sizeof P->st[P->n_st]);
}

static void blob_drop(pool_t *P, int k) {
    free(P->bl[k].b);
    free(P->bl[k].snap.val);
    P->bl[k] = P->bl[--P->n_bl];
    memset(&P->bl[P->n_bl], 0, sizeof P->bl[P->n_bl]);
}

/* fmi2GetFMUstate into *ps; `other`: *ps is a state of the other FMU; `foreign`: a foreign handle */
static fmi2Status w_getstate(inst_t *I, fmi2FMUstate *ps, int other, int foreign) {
    unsigned exp;
    long e0 = I->log.n_err;
    fmi2FMUstate before = ps ? *ps : NULL;
    fmi2Status st;
    if (ps == NULL || other || foreign)
        exp = S_ERR;
    else if (I->mode == M_ERR)
        exp = S_GOOD | S_ERR; /* allowed by the standard, refused by this FMU: either is fine */
    else
        exp = S_GOOD;
    st = I->L->GetFMUstate(I->c, ps);
    check_call(I, st, exp, e0, "fmi2GetFMUstate(%s) in %s",
               ps == NULL ? "NULL" : other ? "&state of the other FMU" : foreign ? "&foreign handle" : *ps ? "&existing state" : "&NULL",
               mode_name(I->mode));
    if (!good(st) && ps != NULL && *ps != before) failf("fmi2GetFMUstate failed but changed *FMUstate");
    if (good(st) && ps != NULL && *ps == NULL) failf("fmi2GetFMUstate returned %s with *FMUstate NULL", status_name(st));
    check_foreign();
    return st;
}

static int state_ok_mode(int mode) { return mode != M_ERR; }

static fmi2Status w_setstate(inst_t *I, state_t *S, fmi2FMUstate raw) {
    unsigned exp;
    long e0 = I->log.n_err;
    fmi2Status st;
    int own = S != NULL && S->L == I->L;
    if (S == NULL)
        exp = S_ERR;
    else if (!own)
        exp = S_ERR;
    else
        exp = state_ok_mode(S->snap.mode) ? S_GOOD : (S_GOOD | S_ERR);
    st = I->L->SetFMUstate(I->c, S ? S->s : raw);
    check_call(I, st, exp, e0, "fmi2SetFMUstate(%s) in %s",
               S == NULL ? (raw ? "foreign handle" : "NULL") : own ? "own state" : "state of the other FMU",
               mode_name(I->mode));
    if (good(st) && own) snap_restore(I, &S->snap);
    check_foreign();
    return st;
}

static void check_layout(lib_t *L, const unsigned char *b, size_t n);

/* ------------------------------------------------------------------------------------------- */
/* serialized layout of fmu_instance.c (header, r[n_vars], x[n_states], FNV-1a checksum), used only
 * to tamper with bytes and recompute the checksum; verified on the first serialized state and the
 * tamper tests skipped if it does not match */

#define OFF_MAGIC 0
#define OFF_VERSION 8
#define OFF_MODE 12
#define OFF_GUID 16
#define OFF_NVARS 80
#define OFF_NSTATES 88
#define OFF_TIME 96
#define OFF_LST 104
#define OFF_DIRTY 112
#define OFF_INIT 116
#define HDR_SIZE 120
#define STATE_MAGIC 0x31554d46444c4552ULL

static uint64_t fnv1a(const unsigned char *p, size_t n) {
    uint64_t h = 1469598103934665603ULL;
    for (size_t i = 0; i < n; i++) {
        h ^= p[i];
        h *= 1099511628211ULL;
    }
    return h;
}

static void check_layout(lib_t *L, const unsigned char *b, size_t n) {
    uint64_t magic, nv, ns, sum;
    uint32_t version;
    if (L->layout >= 0) return;
    L->layout = 0;
    if (n < HDR_SIZE + 8) return;
    memcpy(&magic, b + OFF_MAGIC, 8);
    memcpy(&version, b + OFF_VERSION, 4);
    memcpy(&nv, b + OFF_NVARS, 8);
    memcpy(&ns, b + OFF_NSTATES, 8);
    memcpy(&sum, b + n - 8, 8);
    if (magic != STATE_MAGIC || version != 1 || nv != L->n || ns > 1000000 ||
        n != HDR_SIZE + 8 * (nv + ns) + 8 || sum != fnv1a(b, n - 8) ||
        strncmp((const char *)b + OFF_GUID, L->guid, 63) != 0) {
        fprintf(stderr, "note: %s: serialized FMU state layout not recognised; tamper tests skipped\n", L->id);
        return;
    }
    L->n_states = (size_t)ns;
    L->layout = 1;
}

static void fix_checksum(unsigned char *b, size_t n) {
    uint64_t sum = fnv1a(b, n - 8);
    memcpy(b + n - 8, &sum, 8);
}

static double hostile(rng_t *R);

/* Tamper with a copy of a clean blob, recompute the checksum. Returns 1 when the result is a
 * state the FMU must refuse, 0 when it may accept it (then *snap describes it). */
static int tamper(rng_t *R, const lib_t *L, unsigned char *b, size_t n, snap_t *snap) {
    static const uint32_t valid_modes[] = {M_INST, M_INIT, M_STEP, M_FAILED, M_TERM};
    size_t nv = L->n, ns = L->n_states;
    int invalid = 1;
    uint32_t pick = rbelow(R, 20);
    if (pick >= 16) pick = 10; /* the mode, more often: the only way into stepFailed */
    switch (pick) {
    case 0: { uint64_t m = rnext(R) | 1; if (m == STATE_MAGIC) m ^= 2; memcpy(b + OFF_MAGIC, &m, 8); break; }
    case 1: { uint32_t v = 2 + rbelow(R, 1000); memcpy(b + OFF_VERSION, &v, 4); break; }
    case 2: {
        static const uint32_t bad[] = {0, 3, M_ERR, 64, 0x80000000u, 0xFFFFFFFFu};
        memcpy(b + OFF_MODE, &bad[rbelow(R, 6)], 4);
        break;
    }
    case 3: b[OFF_GUID + rbelow(R, 38)] ^= (unsigned char)(1 + rbelow(R, 255)); break;
    case 4: { uint64_t v = rchance(R, 0.5) ? nv + 1 : UINT64_MAX - rbelow(R, 4); memcpy(b + OFF_NVARS, &v, 8); break; }
    case 5: { uint64_t v = rchance(R, 0.5) ? ns + 1 : UINT64_MAX; memcpy(b + OFF_NSTATES, &v, 8); break; }
    case 6: { double t = rchance(R, 0.5) ? NAN : (rchance(R, 0.5) ? INFINITY : -INFINITY); memcpy(b + (rchance(R, 0.5) ? OFF_TIME : OFF_LST), &t, 8); break; }
    case 7: { double x = rchance(R, 0.5) ? NAN : INFINITY; memcpy(b + HDR_SIZE + 8 * rbelow(R, (uint32_t)nv), &x, 8); break; }
    case 8: {
        /* a parameter or input outside its range */
        size_t tries = 0, i;
        double x = 0.0;
        do {
            i = rbelow(R, (uint32_t)nv);
            tries++;
        } while (tries < 100 && !((L->v[i].causality == CAU_PARAMETER || L->v[i].causality == CAU_INPUT) &&
                                  (L->v[i].positive || L->v[i].max < 1e300 || L->v[i].min > -1e300)));
        if (tries >= 100) { double y = NAN; memcpy(b + HDR_SIZE, &y, 8); break; }
        if (L->v[i].positive && rchance(R, 0.5)) x = rchance(R, 0.5) ? 0.0 : -L->v[i].start;
        else if (L->v[i].max < 1e300 && rchance(R, 0.7)) x = L->v[i].max * 2.0 + 1.0;
        else if (L->v[i].min > -1e300) x = L->v[i].min - 1.0 - fabs(L->v[i].min);
        else x = L->v[i].max * 2.0 + 1.0;
        memcpy(b + HDR_SIZE + 8 * i, &x, 8);
        break;
    }
    case 9:
        if (ns > 0) { double x = NAN; memcpy(b + HDR_SIZE + 8 * (nv + rbelow(R, (uint32_t)ns)), &x, 8); }
        else { double y = NAN; memcpy(b + OFF_TIME, &y, 8); }
        break;
    /* from here on: states the FMU may accept */
    case 10: case 11: {
        uint32_t m = valid_modes[rbelow(R, 5)];
        memcpy(b + OFF_MODE, &m, 4);
        snap->mode = (int)m;
        invalid = 0;
        break;
    }
    case 12: {
        double t = rchance(R, 0.5) ? rrange(R, -1e3, 1e3) : ldexp(rrange(R, -1, 1), (int)rbelow(R, 2000) - 1000);
        memcpy(b + OFF_TIME, &t, 8);
        memcpy(b + OFF_LST, &t, 8);
        snap->time = t;
        invalid = 0;
        break;
    }
    case 13: {
        /* an output, calculated parameter or local: any finite value */
        size_t i = rbelow(R, (uint32_t)nv);
        double x = rrange(R, -1e6, 1e6);
        if (L->v[i].causality == CAU_PARAMETER || L->v[i].causality == CAU_INPUT) {
            if (!settable_now(L, M_INST, (fmi2ValueReference)i, x)) x = L->v[i].start;
            snap->val[i] = x;
        }
        memcpy(b + HDR_SIZE + 8 * i, &x, 8);
        invalid = 0;
        break;
    }
    case 14: {
        int32_t d = (int32_t)rnext(R), in = (int32_t)rnext(R);
        memcpy(b + OFF_DIRTY, &d, 4);
        memcpy(b + OFF_INIT, &in, 4);
        invalid = 0;
        break;
    }
    default:
        if (ns > 0) {
            double x = hostile(R);
            if (!isfinite(x)) x = 1e200;
            memcpy(b + HDR_SIZE + 8 * (nv + rbelow(R, (uint32_t)ns)), &x, 8);
        }
        invalid = 0;
        break;
    }
    fix_checksum(b, n);
    return invalid;
}

/* ------------------------------------------------------------------------------------------- */
/* random values                                                                                */

static double hostile(rng_t *R) {
    switch (rbelow(R, 18)) {
    case 0: return NAN;
    case 1: return -NAN;
    case 2: return INFINITY;
    case 3: return -INFINITY;
    case 4: return DBL_MAX;
    case 5: return -DBL_MAX;
    case 6: return 1e300;
    case 7: return -1e300;
    case 8: return 1e301;
    case 9: return 4.9406564584124654e-324; /* smallest denormal */
    case 10: return -4.9406564584124654e-324;
    case 11: return DBL_MIN / 3.0; /* denormal */
    case 12: return 0.0;
    case 13: return -0.0;
    case 14: return -1.0;
    case 15: {
        uint64_t bits = rnext(R);
        double d;
        memcpy(&d, &bits, sizeof d);
        return d;
    }
    case 16: return (rchance(R, 0.5) ? -1.0 : 1.0) * pow(10.0, rrange(R, -320.0, 308.0));
    default: return rrange(R, -1e6, 1e6);
    }
}

static double value_for(rng_t *R, const var_t *v) {
    double u = runif(R);
    if (u < 0.35) return v->start == 0.0 ? rrange(R, -0.01, 0.01) : v->start * (1.0 + rrange(R, -0.01, 0.01));
    if (u < 0.5) {
        switch (rbelow(R, 5)) {
        case 0: return v->min;
        case 1: return v->max;
        case 2: return nextafter(v->max, INFINITY);
        case 3: return nextafter(v->min, -INFINITY);
        default: return v->positive ? 0.0 : v->start;
        }
    }
    if (u < 0.6 && v->max - v->min < 1e12) return rrange(R, v->min, v->max);
    if (u < 0.65 && v->positive) return pow(10.0, rrange(R, -308.0, -290.0)); /* legal, near underflow */
    if (u < 0.7) return v->start + rrange(R, -10.0, 10.0);
    return hostile(R);
}

static double step_size(rng_t *R) {
    switch (rbelow(R, 16)) {
    case 0: return 0.0;
    case 1: return -0.0;
    case 2: return -rlog(R, 1e-9, 1.0);
    case 3: return NAN;
    case 4: return INFINITY;
    case 5: return rchance(R, 0.5) ? 1e300 : DBL_MAX;
    case 6: return rlog(R, 1e6, 1e12); /* huge: refused by the work bound, or a real step */
    case 7: return rchance(R, 0.5) ? 1e-300 : 4.9406564584124654e-324; /* tiny, denormal */
    case 8: return -INFINITY;
    default: return rlog(R, 1e-7, 1e-4);
    }
}

/* ------------------------------------------------------------------------------------------- */
/* the legal sequence and its record                                                            */

#define MAX_STEPS 40

typedef struct {
    double t0;
    int stop_def;
    double stop;
    size_t n_par;
    fmi2ValueReference par_vr[256];
    double par_val[256];
    int par_in_init;
    int nsteps;
    double h[MAX_STEPS];
    double *u; /* (nsteps + 1) x n_inputs: u[0] in initialisation, u[k + 1] before step k */
} seq_t;

typedef struct {
    double *v;
    size_t n, cap;
} rec_t;

static void rec_push(rec_t *r, double x) {
    if (r->n == r->cap) {
        r->cap = r->cap ? 2 * r->cap : 256;
        r->v = (double *)realloc(r->v, r->cap * sizeof(double));
        if (r->v == NULL) fatal("out of memory");
    }
    r->v[r->n++] = x;
}
static void rec_free(rec_t *r) {
    free(r->v);
    memset(r, 0, sizeof *r);
}

static void make_seq(rng_t *R, const lib_t *L, seq_t *S) {
    memset(S, 0, sizeof *S);
    S->t0 = rchance(R, 0.5) ? 0.0 : rrange(R, 0.0, 100.0);
    S->stop_def = rchance(R, 0.5);
    S->stop = S->t0 + 1.0;
    S->par_in_init = rchance(R, 0.5);
    for (size_t k = 0; k < L->n_params && S->n_par < 256; k++) {
        const var_t *v = &L->v[L->params[k]];
        double x;
        if (!rchance(R, 0.3)) continue;
        if (v->start != 0.0)
            x = v->start * (1.0 + rrange(R, -0.01, 0.01));
        else if (v->min >= 0.0 && strcmp(v->name, "strict_step") != 0)
            /* a feature that is off by default (a limit, a delay, noise, encoder bits, a seed): sometimes
               on, with a whole value, as counts must be; but not strict_step, which makes the legal
               sequence's steps above h_lim_hat errors by design (the random operations still set it) */
            x = fmin(v->max, floor(rrange(R, 0.0, 1.0 + fmin(v->max, 64.0))));
        else
            continue;
        if (!settable_now(L, M_INST, L->params[k], x)) continue;
        S->par_vr[S->n_par] = L->params[k];
        S->par_val[S->n_par++] = x;
    }
    S->nsteps = 3 + (int)rbelow(R, 20);
    for (int k = 0; k < S->nsteps; k++)
        S->h[k] = (k > 0 && rchance(R, 0.3)) ? S->h[k - 1] : rlog(R, 1e-6, 1e-3);
    S->u = (double *)xcalloc((size_t)(S->nsteps + 1) * (L->n_inputs ? L->n_inputs : 1), sizeof(double));
    for (int k = 0; k <= S->nsteps; k++)
        for (size_t i = 0; i < L->n_inputs; i++)
            S->u[(size_t)k * L->n_inputs + i] = L->v[L->inputs[i]].start + rrange(R, -0.5, 0.5);
}

static void free_seq(seq_t *S) {
    free(S->u);
    S->u = NULL;
}

static void legal(fmi2Status st, const char *what, const inst_t *I) {
    if (!good(st)) failf("legal sequence on %s: %s returned %s", I->L->id, what, status_name(st));
}

static void record_all(inst_t *I, rec_t *rec) {
    double *out = (double *)xcalloc(I->L->n, sizeof(double));
    fmi2Status st = w_getreal(I, I->L->all, I->L->n, out);
    legal(st, "fmi2GetReal(all)", I);
    rec_push(rec, (double)st);
    for (size_t i = 0; i < I->L->n; i++) rec_push(rec, out[i]);
    free(out);
}

/* setup .. exit initialisation; I must be in instantiated mode */
static void seq_init(inst_t *I, const seq_t *S, rec_t *rec) {
    const lib_t *L = I->L;
    legal(w_setup(I, 0, 0.0, S->t0, S->stop_def, S->stop), "fmi2SetupExperiment", I);
    if (!S->par_in_init) legal(w_setreal(I, S->par_vr, S->n_par, S->par_val), "fmi2SetReal(parameters)", I);
    legal(w_enter(I), "fmi2EnterInitializationMode", I);
    if (S->par_in_init) legal(w_setreal(I, S->par_vr, S->n_par, S->par_val), "fmi2SetReal(parameters)", I);
    legal(w_setreal(I, L->inputs, L->n_inputs, S->u), "fmi2SetReal(inputs)", I);
    record_all(I, rec);
    legal(w_exit(I), "fmi2ExitInitializationMode", I);
    record_all(I, rec);
}

static void seq_step(inst_t *I, const seq_t *S, int k, rec_t *rec) {
    const lib_t *L = I->L;
    double t = -1.0;
    fmi2Status st;
    legal(w_setreal(I, L->inputs, L->n_inputs, S->u + (size_t)(k + 1) * L->n_inputs), "fmi2SetReal(inputs)", I);
    st = w_dostep(I, I->time, S->h[k], 0); /* states are restored to earlier points */
    legal(st, "fmi2DoStep", I);
    rec_push(rec, (double)st);
    legal(w_realstatus(I, fmi2LastSuccessfulTime, &t), "fmi2GetRealStatus", I);
    rec_push(rec, t);
    record_all(I, rec);
}

static void seq_run(inst_t *I, const seq_t *S, rec_t *rec) {
    seq_init(I, S, rec);
    for (int k = 0; k < S->nsteps; k++) seq_step(I, S, k, rec);
}

/* number of record entries before step k */
static size_t rec_offset(const lib_t *L, int k) { return 2 * (L->n + 1) + (size_t)k * (L->n + 3); }

static void rec_compare(const rec_t *a, size_t a0, const rec_t *b, size_t b0, const char *what, const lib_t *L) {
    if (a->n - a0 != b->n - b0) {
        failf("%s (%s): records of different length %zu and %zu", what, L->id, a->n - a0, b->n - b0);
        return;
    }
    for (size_t i = 0; i < a->n - a0; i++) {
        if (memcmp(&a->v[a0 + i], &b->v[b0 + i], sizeof(double)) != 0) {
            failf("%s (%s): records differ at entry %zu: %.17g vs %.17g", what, L->id, a0 + i, a->v[a0 + i],
                  b->v[b0 + i]);
            return;
        }
    }
}

/* ------------------------------------------------------------------------------------------- */
/* the random phase                                                                             */

static inst_t *pick_inst(rng_t *R, pool_t *P) {
    return P->n_inst ? P->inst[rbelow(R, (uint32_t)P->n_inst)] : NULL;
}

static inst_t *live_of(pool_t *P, const lib_t *L, const inst_t *except) {
    for (int i = 0; i < P->n_inst; i++)
        if (P->inst[i]->L == L && P->inst[i] != except) return P->inst[i];
    return NULL;
}

static void free_states_of(pool_t *P, inst_t *I, const lib_t *L) {
    for (int k = P->n_st - 1; k >= 0; k--) {
        if (P->st[k].L != L) continue;
        {
            long e0 = I->log.n_err;
            fmi2Status st = I->L->FreeFMUstate(I->c, &P->st[k].s);
            check_call(I, st, S_GOOD, e0, "fmi2FreeFMUstate(own state) at clean-up in %s", mode_name(I->mode));
            if (good(st) && P->st[k].s != NULL) failf("fmi2FreeFMUstate returned OK but left *FMUstate non-NULL");
            if (good(st)) state_drop(P, k);
        }
    }
}

static void pool_remove_inst(pool_t *P, inst_t *I) {
    if (live_of(P, I->L, I) == NULL) free_states_of(P, I, I->L);
    for (int i = 0; i < P->n_inst; i++)
        if (P->inst[i] == I) {
            P->inst[i] = P->inst[--P->n_inst];
            break;
        }
    free_instance(I);
}

static void op_instantiate(rng_t *R, pool_t *P) {
    lib_t *L = P->libs[P->n_libs > 1 && rchance(R, 0.3) ? 1 : 0];
    inst_t *I;
    char name[96];
    const char *iname, *guid = L->guid;
    char badguid[300];
    fmi2Type type = fmi2CoSimulation;
    const fmi2CallbackFunctions *cb;
    int expect_null = 0, may_null = 0, kind = (int)rbelow(R, 14), no_logger = 0;
    snprintf(name, sizeof name, "fz%ld_%ld", G.case_no, G.op_no);
    I = inst_new(L, name);
    cb = &I->cb;
    iname = I->name;
    switch (kind) {
    case 0: case 1: case 2: break; /* valid */
    case 3: {
        /* a wrong GUID */
        size_t n = strlen(L->guid);
        snprintf(badguid, sizeof badguid, "%s", L->guid);
        switch (rbelow(R, 7)) {
        case 0: badguid[rbelow(R, (uint32_t)n)] ^= 0x01; break;
        case 1: badguid[n > 1 ? n - 1 : 0] = '\0'; break;
        case 2: snprintf(badguid, sizeof badguid, "%s ", L->guid); break;
        case 3: badguid[0] = '\0'; break;
        case 4: snprintf(badguid, sizeof badguid, "%%s%%s%%n%%p%%x{%s}", L->guid); break;
        case 5: snprintf(badguid, sizeof badguid, "%s", P->n_libs > 1 ? (P->libs[0] == L ? P->libs[1]->guid : P->libs[0]->guid) : "{00000000-0000-0000-0000-000000000000}"); break;
        default:
            for (size_t i = 0; i < n; i++)
                if (badguid[i] >= 'a' && badguid[i] <= 'f') { badguid[i] = (char)(badguid[i] - 'a' + 'A'); break; }
            break;
        }
        guid = badguid;
        expect_null = 1;
        break;
    }
    case 4: guid = NULL; expect_null = 1; break;
    case 5: type = rchance(R, 0.7) ? fmi2ModelExchange : (fmi2Type)(rchance(R, 0.5) ? 7 : -1); expect_null = 1; break;
    case 6: cb = NULL; expect_null = 1; break;
    case 7: iname = NULL; expect_null = 1; I->log.expect_name = NULL; break;
    case 8: snprintf(I->name, sizeof I->name, "%s", ""); iname = I->name; may_null = 1; break;
    case 9: copy_str(I->name, sizeof I->name, "%s%s%n%p%%-hostile"); iname = I->name; break;
    case 10: I->cb.logger = NULL; no_logger = 1; may_null = 1; break;
    case 11: I->cb.allocateMemory = NULL; I->cb.freeMemory = NULL; may_null = 1; break;
    case 12: {
        /* a very long name: longer than any message buffer */
        static char longname[6000];
        memset(longname, 'n', sizeof longname - 1);
        longname[sizeof longname - 1] = '\0';
        iname = longname;
        I->log.expect_name = longname;
        break;
    }
    default: break;
    }
    {
        long e0 = I->log.n_err;
        int res_null = rchance(R, 0.2);
        I->c = L->Instantiate(iname, type, guid, res_null ? NULL : "file:///tmp", cb, rchance(R, 0.5) ? fmi2True : fmi2False,
                              rchance(R, 0.3) ? fmi2True : fmi2False);
        G.calls++;
        if (I->c == NULL && !expect_null && !may_null)
            failf("fmi2Instantiate (variant %d) with valid arguments returned NULL", kind);
        if (I->c != NULL && expect_null) failf("fmi2Instantiate (variant %d) should have refused, returned an instance", kind);
        if (I->c == NULL && cb != NULL && !no_logger && I->log.n_err == e0)
            failf("fmi2Instantiate (variant %d) returned NULL without an error message", kind);
    }
    if (I->c == NULL) {
        inst_delete(I);
        return;
    }
    I->nolog = no_logger;
    if (P->n_inst >= MAX_INST || kind == 12) {
        probe(I);
        free_instance(I);
        return;
    }
    P->inst[P->n_inst++] = I;
}

static void op_setreal(rng_t *R, inst_t *I) {
    const lib_t *L = I->L;
    size_t n;
    fmi2ValueReference *vr;
    double *val;
    uint32_t k = rbelow(R, 10);
    n = k == 0 ? 0 : k < 7 ? 1 + rbelow(R, 3) : rbelow(R, (uint32_t)L->n + 4);
    vr = (fmi2ValueReference *)xcalloc(n, sizeof *vr);
    val = (double *)xcalloc(n, sizeof *val);
    for (size_t i = 0; i < n; i++) {
        double u = runif(R);
        if (u < 0.6 && L->n_settable)
            vr[i] = L->settable[rbelow(R, (uint32_t)L->n_settable)];
        else if (u < 0.85)
            vr[i] = (fmi2ValueReference)rbelow(R, (uint32_t)L->n);
        else
            vr[i] = rchance(R, 0.5) ? (fmi2ValueReference)(L->n + rbelow(R, 4)) : (fmi2ValueReference)(0xFFFFFFFFu - rbelow(R, 3));
        val[i] = vr[i] < L->n ? value_for(R, &L->v[vr[i]]) : hostile(R);
    }
    switch (rbelow(R, 20)) {
    case 0: w_setreal(I, NULL, n ? n : 1, val); break;
    case 1: w_setreal(I, vr, n ? n : 1, NULL); break;
    default: w_setreal(I, n == 0 && rchance(R, 0.5) ? NULL : vr, n, n == 0 && rchance(R, 0.5) ? NULL : val); break;
    }
    free(vr);
    free(val);
}

static void op_getreal(rng_t *R, inst_t *I) {
    const lib_t *L = I->L;
    uint32_t k = rbelow(R, 10);
    size_t n = k == 0 ? 0 : k < 6 ? 1 + rbelow(R, 3) : rbelow(R, (uint32_t)L->n + 4);
    fmi2ValueReference *vr = (fmi2ValueReference *)xcalloc(n, sizeof *vr);
    double *out = (double *)xcalloc(n, sizeof *out);
    for (size_t i = 0; i < n; i++)
        vr[i] = rchance(R, 0.9) ? (fmi2ValueReference)rbelow(R, (uint32_t)L->n)
                                : (fmi2ValueReference)(L->n + rbelow(R, 1000000));
    switch (rbelow(R, 20)) {
    case 0: w_getreal(I, NULL, n ? n : 1, out); break;
    case 1: w_getreal(I, vr, n ? n : 1, NULL); break;
    default: w_getreal(I, vr, n, out); break;
    }
    free(vr);
    free(out);
}

static void op_dostep(rng_t *R, inst_t *I) {
    double t, h = step_size(R), scale = fmax(1.0, fabs(I->time));
    switch (rbelow(R, 12)) {
    case 0: t = I->time * (1.0 + 1e-13) + (rchance(R, 0.5) ? 1e-13 : -1e-13) * scale; break; /* within tolerance */
    case 1: t = I->time + (rchance(R, 0.5) ? 1e-6 : -1e-6) * scale; break;                     /* outside */
    case 2: t = I->time + rrange(R, 1.0, 10.0) * scale; break;
    case 3: t = rchance(R, 0.5) ? NAN : (rchance(R, 0.5) ? INFINITY : -INFINITY); break;
    case 4: t = 0.0; break;
    case 5: t = hostile(R); break;
    default: t = I->time; break;
    }
    w_dostep(I, t, h, (int)rbelow(R, 2));
}

/* one step along the legal path (setup, init, values, exit, steps, reset), with legal but not
 * necessarily gentle values: this is what gets instances into every mode with odd values */
static void op_walk(rng_t *R, inst_t *I) {
    const lib_t *L = I->L;
    switch (I->mode) {
    case M_INST:
        if (rchance(R, 0.4)) w_setup(I, rchance(R, 0.5), 1e-6, rchance(R, 0.5) ? 0.0 : rrange(R, 0.0, 10.0), 0, 0.0);
        else w_enter(I);
        break;
    case M_INIT:
    case M_STEP: {
        size_t n = 1 + rbelow(R, 6);
        fmi2ValueReference vr[6];
        double val[6];
        const fmi2ValueReference *pool = I->mode == M_INIT || L->n_inputs == 0 ? L->settable : L->inputs;
        size_t np = I->mode == M_INIT || L->n_inputs == 0 ? L->n_settable : L->n_inputs;
        for (size_t i = 0; np > 0 && i < n; i++) {
            vr[i] = pool[rbelow(R, (uint32_t)np)];
            val[i] = value_for(R, &L->v[vr[i]]);
        }
        if (np > 0 && rchance(R, 0.7)) w_setreal(I, vr, n, val);
        if (I->mode == M_INIT) {
            if (rchance(R, 0.5)) w_exit(I);
        } else {
            w_dostep(I, I->time, rchance(R, 0.1) ? step_size(R) : rlog(R, 1e-7, 1e-4), 0);
        }
        break;
    }
    case M_FAILED:
        if (rchance(R, 0.5)) w_terminate(I);
        else w_reset(I);
        break;
    default:
        w_reset(I);
        break;
    }
}

static void op_setup(rng_t *R, inst_t *I) {
    double start, stop;
    int tol_def = rchance(R, 0.5), stop_def = rchance(R, 0.5);
    double tol = rchance(R, 0.7) ? rlog(R, 1e-12, 1e-2) : hostile(R);
    switch (rbelow(R, 5)) {
    case 0: case 1: start = 0.0; break;
    case 2: start = rrange(R, -10.0, 1000.0); break;
    default: start = hostile(R); break;
    }
    switch (rbelow(R, 5)) {
    case 0: stop = start + rlog(R, 1e-6, 1e3); break;
    case 1: stop = start; break;
    case 2: stop = start - 1.0; break;
    default: stop = hostile(R); break;
    }
    w_setup(I, tol_def, tol, start, stop_def, stop);
}

static void op_debuglog(rng_t *R, inst_t *I) {
    fmi2String cats[8];
    size_t n = 0;
    int on = rchance(R, 0.5);
    switch (rbelow(R, 7)) {
    case 0: n = 0; break;
    case 1: case 2:
        n = 1 + rbelow(R, FMU_N_LOG_CATEGORIES);
        for (size_t k = 0; k < n; k++) cats[k] = CATEGORIES[rbelow(R, FMU_N_LOG_CATEGORIES)];
        break;
    case 3:
        n = 2;
        cats[0] = CATEGORIES[0];
        cats[1] = rchance(R, 0.5) ? "logNothing" : (rchance(R, 0.5) ? "" : "%s%n%s%n");
        break;
    case 4: n = 1; cats[0] = NULL; break;
    case 5: n = 2; cats[0] = CATEGORIES[FMU_N_LOG_CATEGORIES - 1]; cats[1] = NULL; break;
    default:
        w_debuglog(I, on, 1 + rbelow(R, 3), NULL);
        return;
    }
    w_debuglog(I, on, n, cats);
}

static state_t *pick_state(rng_t *R, pool_t *P) { return P->n_st ? &P->st[rbelow(R, (uint32_t)P->n_st)] : NULL; }

static void op_getstate(rng_t *R, pool_t *P, inst_t *I) {
    uint32_t k = rbelow(R, 10);
    state_t *S = pick_state(R, P);
    if (k < 5 || (k < 8 && S == NULL)) {
        fmi2FMUstate s = NULL;
        fmi2Status st;
        if (P->n_st >= MAX_STATES) return;
        st = w_getstate(I, &s, 0, 0);
        if (s != NULL) {
            state_t *N = &P->st[P->n_st++];
            N->L = I->L;
            N->s = s;
            snap_take(&N->snap, I);
            if (!good(st)) failf("fmi2GetFMUstate failed but returned a state");
        }
    } else if (k < 8) {
        int other = S->L != I->L;
        fmi2FMUstate before = S->s;
        fmi2Status st = w_getstate(I, &S->s, other, 0);
        if (S->s == NULL) {
            failf("fmi2GetFMUstate set an existing *FMUstate to NULL");
            S->s = before; /* leak rather than lose track */
        }
        if (good(st)) {
            if (other) S->L = I->L; /* the FMU took it over (wrongly): it is now one of its states */
            snap_take(&S->snap, I);
        }
    } else if (k == 8) {
        fmi2FMUstate f = (fmi2FMUstate)FOREIGN.b;
        w_getstate(I, &f, 0, 1);
        if (f != (fmi2FMUstate)FOREIGN.b) failf("fmi2GetFMUstate replaced a foreign handle");
    } else {
        w_getstate(I, NULL, 0, 0);
    }
}

static void op_setstate(rng_t *R, pool_t *P, inst_t *I) {
    uint32_t k = rbelow(R, 10);
    state_t *S = pick_state(R, P);
    if (k < 7 && S != NULL)
        w_setstate(I, S, NULL);
    else if (k < 9)
        w_setstate(I, NULL, (fmi2FMUstate)FOREIGN.b);
    else
        w_setstate(I, NULL, NULL);
}

static void op_freestate(rng_t *R, pool_t *P, inst_t *I) {
    uint32_t k = rbelow(R, 10);
    int idx = P->n_st ? (int)rbelow(R, (uint32_t)P->n_st) : -1;
    long e0 = I->log.n_err;
    fmi2Status st;
    if (k < 6 && idx >= 0) {
        state_t *S = &P->st[idx];
        int own = S->L == I->L;
        st = I->L->FreeFMUstate(I->c, &S->s);
        check_call(I, st, own ? S_GOOD : S_ERR, e0, "fmi2FreeFMUstate(%s) in %s", own ? "own state" : "state of the other FMU",
                   mode_name(I->mode));
        if (good(st) && S->s != NULL) failf("fmi2FreeFMUstate returned OK but left *FMUstate non-NULL");
        if (!good(st) && S->s == NULL) failf("fmi2FreeFMUstate failed but set *FMUstate to NULL");
        if (good(st) && S->s == NULL) {
            /* freeing twice through the same variable: now NULL, nothing to do */
            fmi2FMUstate again = NULL;
            state_drop(P, idx);
            e0 = I->log.n_err;
            st = I->L->FreeFMUstate(I->c, &again);
            check_call(I, st, S_GOOD, e0, "fmi2FreeFMUstate(&NULL) (second free) in %s", mode_name(I->mode));
        }
    } else if (k < 8) {
        fmi2FMUstate f = (fmi2FMUstate)FOREIGN.b;
        st = I->L->FreeFMUstate(I->c, &f);
        check_call(I, st, S_ERR, e0, "fmi2FreeFMUstate(&foreign handle) in %s", mode_name(I->mode));
        check_foreign();
    } else if (k == 8) {
        fmi2FMUstate z = NULL;
        st = I->L->FreeFMUstate(I->c, &z);
        check_call(I, st, S_GOOD, e0, "fmi2FreeFMUstate(&NULL) in %s", mode_name(I->mode));
    } else {
        st = I->L->FreeFMUstate(I->c, NULL);
        check_call(I, st, S_GOOD | S_ERR, e0, "fmi2FreeFMUstate(NULL) in %s", mode_name(I->mode));
    }
}

static void op_serialize(rng_t *R, pool_t *P, inst_t *I) {
    state_t *S = pick_state(R, P);
    size_t size = 0, bufsize;
    unsigned char *buf;
    long e0 = I->log.n_err;
    fmi2Status st;
    int own;
    uint32_t k = rbelow(R, 12);
    if (S == NULL || k == 0) {
        /* size and serialization of NULL / foreign handles, NULL size pointer */
        fmi2FMUstate h = rchance(R, 0.5) ? NULL : (fmi2FMUstate)FOREIGN.b;
        unsigned char small[16];
        st = I->L->SerializedFMUstateSize(I->c, h, &size);
        check_call(I, st, S_ERR, e0, "fmi2SerializedFMUstateSize(%s) in %s", h ? "foreign" : "NULL", mode_name(I->mode));
        e0 = I->log.n_err;
        st = I->L->SerializeFMUstate(I->c, h, (fmi2Byte *)small, sizeof small);
        check_call(I, st, S_ERR, e0, "fmi2SerializeFMUstate(%s) in %s", h ? "foreign" : "NULL", mode_name(I->mode));
        if (S != NULL) {
            e0 = I->log.n_err;
            st = I->L->SerializedFMUstateSize(I->c, S->s, NULL);
            check_call(I, st, S_ERR, e0, "fmi2SerializedFMUstateSize(size NULL) in %s", mode_name(I->mode));
        }
        check_foreign();
        return;
    }
    own = S->L == I->L;
    st = I->L->SerializedFMUstateSize(I->c, S->s, &size);
    check_call(I, st, own ? S_GOOD : S_ERR, e0, "fmi2SerializedFMUstateSize(%s) in %s", own ? "own state" : "state of the other FMU",
               mode_name(I->mode));
    if (own && good(st)) {
        if (size == 0 || size > (1u << 24)) {
            failf("fmi2SerializedFMUstateSize = %zu", size);
            return;
        }
        if (I->L->ser_size == 0) I->L->ser_size = size;
        if (size != I->L->ser_size) failf("fmi2SerializedFMUstateSize changed from %zu to %zu", I->L->ser_size, size);
    }
    if (!own) size = S->L->ser_size ? S->L->ser_size : 512;
    switch (k % 6) {
    case 1: bufsize = size + 1 + rbelow(R, 64); break;           /* oversize */
    case 2: bufsize = size > 0 ? rbelow(R, (uint32_t)size) : 0; break; /* undersize */
    default: bufsize = size; break;
    }
    /* the buffer is exactly bufsize bytes: ASan sees any write past it */
    buf = (unsigned char *)malloc(bufsize ? bufsize : 1);
    if (buf == NULL) fatal("out of memory");
    memset(buf, 0xA5, bufsize ? bufsize : 1);
    e0 = I->log.n_err;
    if (k == 5) {
        st = I->L->SerializeFMUstate(I->c, S->s, NULL, size);
        check_call(I, st, S_ERR, e0, "fmi2SerializeFMUstate(bytes NULL) in %s", mode_name(I->mode));
        free(buf);
        return;
    }
    st = I->L->SerializeFMUstate(I->c, S->s, (fmi2Byte *)buf, bufsize);
    check_call(I, st, own && bufsize >= size ? S_GOOD : S_ERR, e0, "fmi2SerializeFMUstate(%s, %zu of %zu bytes) in %s",
               own ? "own state" : "state of the other FMU", bufsize, size, mode_name(I->mode));
    for (size_t i = size; i < bufsize; i++)
        if (buf[i] != 0xA5) {
            failf("fmi2SerializeFMUstate wrote byte %zu of a buffer, past the %zu bytes of the state", i, size);
            break;
        }
    if (own && good(st) && bufsize >= size) {
        check_layout(I->L, buf, size);
        if (P->n_bl < MAX_BLOBS) {
            blob_t *B = &P->bl[P->n_bl++];
            B->L = I->L;
            B->b = buf;
            B->n = size;
            snap_copy(&B->snap, &S->snap, I->L->n);
            return;
        }
    }
    free(buf);
}

static void op_deserialize(rng_t *R, pool_t *P, inst_t *I) {
    blob_t *B = P->n_bl ? &P->bl[rbelow(R, (uint32_t)P->n_bl)] : NULL;
    unsigned char *buf;
    size_t n;
    int own, expect_refuse, may_refuse = 0, variant = (int)rbelow(R, 10), target;
    snap_t snap;
    fmi2FMUstate s = NULL, *ps = &s, before;
    state_t *T = NULL;
    long e0 = I->log.n_err;
    fmi2Status st;
    char what[128];
    if (B == NULL) return;
    memset(&snap, 0, sizeof snap);
    snap_copy(&snap, &B->snap, B->L->n);
    own = B->L == I->L;
    n = B->n;
    if (variant == 2) n = rbelow(R, (uint32_t)B->n);         /* truncated */
    if (variant == 3) n = B->n + 1 + rbelow(R, 100);        /* oversize */
    buf = (unsigned char *)malloc(n ? n : 1);
    if (buf == NULL) fatal("out of memory");
    memset(buf, 0, n ? n : 1);
    memcpy(buf, B->b, n < B->n ? n : B->n);
    expect_refuse = !own;
    switch (variant) {
    case 2: expect_refuse = 1; snprintf(what, sizeof what, "truncated to %zu bytes", n); break;
    case 3: may_refuse = 1; snprintf(what, sizeof what, "oversize %zu bytes", n); break;
    case 4: {
        int flips = 1 + (int)rbelow(R, 4);
        for (int f = 0; f < flips; f++) buf[rbelow(R, (uint32_t)n)] ^= (unsigned char)(1 + rbelow(R, 255));
        expect_refuse = 1;
        snprintf(what, sizeof what, "%d random byte flips", flips);
        break;
    }
    case 5: case 6:
        if (own && I->L->layout == 1) {
            int inv = tamper(R, I->L, buf, n, &snap);
            expect_refuse = inv;
            may_refuse = !inv;
            snprintf(what, sizeof what, "tampered (%s) with a valid checksum", inv ? "invalid" : "plausible");
        } else {
            snprintf(what, sizeof what, "clean");
        }
        break;
    default: snprintf(what, sizeof what, "clean"); break;
    }
    /* target: new, an existing state (own or other), a foreign handle, NULL pointer; NULL bytes */
    target = (int)rbelow(R, 10);
    if (target >= 5 && target < 8 && P->n_st > 0) {
        T = pick_state(R, P);
        ps = &T->s;
        if (T->L != I->L) expect_refuse = 1, may_refuse = 0;
    } else if (target == 8) {
        s = (fmi2FMUstate)FOREIGN.b;
        expect_refuse = 1, may_refuse = 0;
    } else if (target == 9) {
        ps = rchance(R, 0.5) ? NULL : ps;
        if (ps == NULL) expect_refuse = 1, may_refuse = 0;
    }
    if (P->n_st >= MAX_STATES && T == NULL && ps == &s && s == NULL) {
        /* no room for a new one: only refused variants */
        expect_refuse = 1;
        variant = 2;
        n = 0;
    }
    before = ps ? *ps : NULL;
    e0 = I->log.n_err;
    if (target == 9 && ps != NULL) {
        st = I->L->DeSerializeFMUstate(I->c, NULL, n, ps);
        check_call(I, st, S_ERR, e0, "fmi2DeSerializeFMUstate(bytes NULL) in %s", mode_name(I->mode));
    } else {
        st = I->L->DeSerializeFMUstate(I->c, (const fmi2Byte *)buf, n, ps);
        check_call(I, st, expect_refuse ? S_ERR : may_refuse ? (S_GOOD | S_ERR) : S_GOOD, e0,
                   "fmi2DeSerializeFMUstate(%s bytes of %s into %s) in %s", what, own ? "this FMU" : "the other FMU",
                   ps == NULL ? "NULL" : T ? (T->L == I->L ? "an existing state" : "a state of the other FMU")
                                           : s == (fmi2FMUstate)FOREIGN.b ? "a foreign handle" : "a new state",
                   mode_name(I->mode));
    }
    check_foreign();
    if (ps != NULL) {
        if (!good(st) && *ps != before) failf("fmi2DeSerializeFMUstate failed but changed *FMUstate");
        if (good(st) && *ps == NULL) failf("fmi2DeSerializeFMUstate returned OK with *FMUstate NULL");
        if (good(st) && *ps != NULL) {
            if (T != NULL) {
                T->L = I->L;
                snap_copy(&T->snap, &snap, I->L->n);
            } else if (s != NULL && s != (fmi2FMUstate)FOREIGN.b && P->n_st < MAX_STATES) {
                state_t *N = &P->st[P->n_st++];
                N->L = I->L;
                N->s = s;
                snap_copy(&N->snap, &snap, I->L->n);
                if (may_refuse && rchance(R, 0.5)) {
                    /* a plausible tampered state: restore it and go on fuzzing from there */
                    w_setstate(I, N, NULL);
                }
            } else if (s != NULL && s != (fmi2FMUstate)FOREIGN.b) {
                I->L->FreeFMUstate(I->c, &s);
            }
        }
    }
    free(snap.val);
    free(buf);
}

static void op_nosuch(rng_t *R, inst_t *I) {
    /* Integer, Boolean, String: the FMUs have none */
    size_t n = rchance(R, 0.4) ? 0 : 1 + rbelow(R, 4);
    fmi2ValueReference vr[4] = {0, 1, (fmi2ValueReference)I->L->n, 0xFFFFFFFFu};
    fmi2Integer iv[4] = {0, 1, -1, 42};
    fmi2Boolean bv[4] = {0, 1, 1, 0};
    fmi2String sv[4] = {"", "x", "%s%n", NULL};
    int get = rchance(R, 0.5), type = (int)rbelow(R, 3), nullarr = rchance(R, 0.15);
    int legal = (I->mode & (get ? MASK_GETREAL : MASK_SETREAL)) != 0;
    long e0 = I->log.n_err;
    fmi2Status st;
    const fmi2ValueReference *pv = nullarr ? NULL : vr;
    if (get) {
        st = type == 0 ? I->L->GetInteger(I->c, pv, n, nullarr ? NULL : iv)
           : type == 1 ? I->L->GetBoolean(I->c, pv, n, nullarr ? NULL : bv)
                       : I->L->GetString(I->c, pv, n, nullarr ? NULL : sv);
    } else {
        st = type == 0 ? I->L->SetInteger(I->c, pv, n, nullarr ? NULL : iv)
           : type == 1 ? I->L->SetBoolean(I->c, pv, n, nullarr ? NULL : bv)
                       : I->L->SetString(I->c, pv, n, nullarr ? NULL : sv);
    }
    check_call(I, st, legal && n == 0 ? S_GOOD : S_ERR, e0, "fmi2%s%s(nvr %zu%s) in %s", get ? "Get" : "Set",
               type == 0 ? "Integer" : type == 1 ? "Boolean" : "String", n, nullarr ? ", arrays NULL" : "",
               mode_name(I->mode));
}

static void op_status(rng_t *R, inst_t *I) {
    int legal = (I->mode & MASK_STATUS) != 0;
    fmi2StatusKind kind = rchance(R, 0.8) ? (fmi2StatusKind)rbelow(R, 4) : (fmi2StatusKind)(rchance(R, 0.5) ? 99 : -1);
    int valid_kind = (unsigned)kind <= (unsigned)fmi2Terminated;
    long e0 = I->log.n_err;
    fmi2Status st;
    switch (rbelow(R, 5)) {
    case 0: {
        fmi2Status v = fmi2Fatal;
        st = I->L->GetStatus(I->c, kind, rchance(R, 0.9) ? &v : NULL);
        check_call(I, st, legal ? (S_OK | S_DISCARD | (valid_kind ? 0u : S_ERR)) : S_ERR, e0, "fmi2GetStatus(kind %d) in %s",
                   (int)kind, mode_name(I->mode));
        break;
    }
    case 1: {
        double v = 0.0;
        w_realstatus(I, kind, rchance(R, 0.9) ? &v : NULL);
        break;
    }
    case 2: {
        fmi2Integer v = 0;
        st = I->L->GetIntegerStatus(I->c, kind, rchance(R, 0.9) ? &v : NULL);
        check_call(I, st, legal ? (S_OK | S_DISCARD | S_ERR) : S_ERR, e0, "fmi2GetIntegerStatus(kind %d) in %s", (int)kind,
                   mode_name(I->mode));
        break;
    }
    case 3: {
        fmi2Boolean v = 7;
        int withv = rchance(R, 0.9);
        st = I->L->GetBooleanStatus(I->c, kind, withv ? &v : NULL);
        check_call(I, st, legal ? (kind == fmi2Terminated && withv ? (S_OK | S_DISCARD) : (S_OK | S_DISCARD | S_ERR)) : S_ERR,
                   e0, "fmi2GetBooleanStatus(kind %d) in %s", (int)kind, mode_name(I->mode));
        if (st == fmi2OK && withv && v != fmi2True && v != fmi2False) failf("fmi2GetBooleanStatus gave %d", (int)v);
        break;
    }
    default: {
        fmi2String v = NULL;
        st = I->L->GetStringStatus(I->c, kind, rchance(R, 0.9) ? &v : NULL);
        check_call(I, st, legal ? (S_OK | S_DISCARD | S_ERR) : S_ERR, e0, "fmi2GetStringStatus(kind %d) in %s", (int)kind,
                   mode_name(I->mode));
        break;
    }
    }
}

static void op_derivatives(rng_t *R, inst_t *I) {
    /* the first entry names no variable: any call with n > 0 is illegal on both FMUs (the
     * controller accepts derivatives of q and q_d, tested in tests/test_controller_fmu.py) */
    fmi2ValueReference vr[3] = {(fmi2ValueReference)I->L->n, 1, 0};
    fmi2Integer order[3] = {1, 2, 0};
    double v[3] = {1.0, NAN, -1.0};
    size_t n = rchance(R, 0.4) ? 0 : 1 + rbelow(R, 3);
    long e0 = I->log.n_err;
    fmi2Status st;
    switch (rbelow(R, 4)) {
    case 0:
        st = I->L->GetDirectionalDerivative(I->c, vr, n, vr, n, v, v);
        check_call(I, st, S_ERR, e0, "fmi2GetDirectionalDerivative(n %zu) in %s (providesDirectionalDerivative=false)", n,
                   mode_name(I->mode));
        break;
    case 1:
        st = I->L->SetRealInputDerivatives(I->c, vr, n, order, v);
        check_call(I, st, (I->mode & MASK_SETREAL) && n == 0 ? S_GOOD : S_ERR, e0, "fmi2SetRealInputDerivatives(n %zu) in %s",
                   n, mode_name(I->mode));
        break;
    case 2:
        st = I->L->GetRealOutputDerivatives(I->c, vr, n, order, v);
        check_call(I, st, (I->mode & MASK_OUTDER) && n == 0 ? S_GOOD : S_ERR, e0,
                   "fmi2GetRealOutputDerivatives(n %zu) in %s", n, mode_name(I->mode));
        break;
    default:
        st = I->L->CancelStep(I->c);
        check_call(I, st, S_ERR, e0, "fmi2CancelStep in %s (no step is ever in progress)", mode_name(I->mode));
        break;
    }
}

static void op_null_instance(rng_t *R, lib_t *L) {
    fmi2ValueReference vr[1] = {0};
    double v[1] = {0.0};
    fmi2FMUstate s = NULL;
    size_t size = 0;
    fmi2Status st;
    const char *what;
    switch (rbelow(R, 12)) {
    case 0: st = L->GetReal(NULL, vr, 1, v); what = "fmi2GetReal"; break;
    case 1: st = L->SetReal(NULL, vr, 1, v); what = "fmi2SetReal"; break;
    case 2: st = L->DoStep(NULL, 0.0, 1e-3, fmi2False); what = "fmi2DoStep"; break;
    case 3: st = L->SetupExperiment(NULL, fmi2False, 0.0, 0.0, fmi2False, 0.0); what = "fmi2SetupExperiment"; break;
    case 4: st = L->EnterInitializationMode(NULL); what = "fmi2EnterInitializationMode"; break;
    case 5: st = L->ExitInitializationMode(NULL); what = "fmi2ExitInitializationMode"; break;
    case 6: st = L->Terminate(NULL); what = "fmi2Terminate"; break;
    case 7: st = L->Reset(NULL); what = "fmi2Reset"; break;
    case 8: st = L->GetFMUstate(NULL, &s); what = "fmi2GetFMUstate"; break;
    case 9: st = L->SerializedFMUstateSize(NULL, NULL, &size); what = "fmi2SerializedFMUstateSize"; break;
    case 10: st = L->SetDebugLogging(NULL, fmi2True, 0, NULL); what = "fmi2SetDebugLogging"; break;
    default: L->FreeInstance(NULL); st = fmi2Error; what = "fmi2FreeInstance"; break;
    }
    G.calls++;
    if (st != fmi2Error) failf("%s(NULL instance) returned %s, expected fmi2Error", what, status_name(st));
    if (s != NULL) failf("fmi2GetFMUstate(NULL instance) returned a state");
}

/* after every operation: the instance still answers, consistently with the shadow */
static void probe(inst_t *I) {
    const lib_t *L = I->L;
    double *out = (double *)xcalloc(L->n, sizeof(double));
    w_getreal(I, L->all, L->n, out);
    free(out);
    if (I->mode & MASK_STATUS) {
        double t = NAN;
        w_realstatus(I, fmi2LastSuccessfulTime, &t);
    }
    check_foreign();
}

static void random_op(rng_t *R, pool_t *P) {
    inst_t *I = pick_inst(R, P);
    uint32_t w = rbelow(R, 100);
    if (I == NULL || w < 4) {
        op_instantiate(R, P);
        return;
    }
    if (w < 6) {
        if (!I->protect) pool_remove_inst(P, I);
        return;
    }
    if (w < 9) G.op = "setup", op_setup(R, I);
    else if (w < 11) G.op = "enter", w_enter(I);
    else if (w < 13) G.op = "exit", w_exit(I);
    else if (w < 15) G.op = "terminate", w_terminate(I);
    else if (w < 17) G.op = "reset", w_reset(I);
    else if (w < 32) G.op = "walk", op_walk(R, I);
    else if (w < 42) G.op = "setreal", op_setreal(R, I);
    else if (w < 45) G.op = "getreal", op_getreal(R, I);
    else if (w < 55) G.op = "dostep", op_dostep(R, I);
    else if (w < 58) G.op = "debuglog", op_debuglog(R, I);
    else if (w < 64) G.op = "getstate", op_getstate(R, P, I);
    else if (w < 70) G.op = "setstate", op_setstate(R, P, I);
    else if (w < 74) G.op = "freestate", op_freestate(R, P, I);
    else if (w < 81) G.op = "serialize", op_serialize(R, P, I);
    else if (w < 89) G.op = "deserialize", op_deserialize(R, P, I);
    else if (w < 92) G.op = "nosuch", op_nosuch(R, I);
    else if (w < 95) G.op = "status", op_status(R, I);
    else if (w < 98) G.op = "derivatives", op_derivatives(R, I);
    else G.op = "null instance", op_null_instance(R, I->L);
    probe(I);
}

static void pool_clear(pool_t *P) {
    /* states through a live instance of their FMU, then the instances, then the blobs */
    while (P->n_st > 0) {
        lib_t *L = P->st[P->n_st - 1].L;
        inst_t *I = live_of(P, L, NULL);
        int before = P->n_st;
        if (I == NULL) failf("internal: a state outlived every instance of its FMU");
        else free_states_of(P, I, L);
        if (P->n_st == before) state_drop(P, P->n_st - 1); /* refused free: forget it (LSan will tell) */
    }
    while (P->n_inst > 0) {
        inst_t *I = P->inst[--P->n_inst];
        free_instance(I);
    }
    while (P->n_bl > 0) blob_drop(P, P->n_bl - 1);
}

/* ------------------------------------------------------------------------------------------- */
/* one case                                                                                     */

static int run_case(lib_t *A_lib, lib_t *B_lib, uint64_t seed, long case_no, int ops) {
    rng_t R = {seed ^ (0xA24BAED4963EE407ULL * (uint64_t)(case_no + 1))};
    pool_t P;
    seq_t S, S2, S3;
    rec_t r1 = {0}, r2 = {0}, r3 = {0};
    inst_t *A, *B;
    char name[64];
    int nops;
    long fail0 = G.case_failures;
    memset(&P, 0, sizeof P);
    P.libs[P.n_libs++] = A_lib;
    if (B_lib) P.libs[P.n_libs++] = B_lib;
    G.case_no = case_no;
    G.op_no = 0;
    rnext(&R);
    make_seq(&R, A_lib, &S);

    /* 1. the legal sequence on a fresh instance */
    G.op = "legal sequence (fresh)";
    snprintf(name, sizeof name, "A%ld", case_no);
    A = instantiate_ok(A_lib, name, rchance(&R, 0.2));
    if (A == NULL) goto done;
    seq_run(A, &S, &r1);
    A->protect = 1;
    P.inst[P.n_inst++] = A;

    /* 2. random operations */
    nops = ops > 0 ? ops : 20 + (int)rbelow(&R, 81);
    for (int k = 0; k < nops; k++) {
        G.op_no = k + 1;
        G.op = "instance";
        random_op(&R, &P);
    }
    G.op_no = 0;

    /* 3. fmi2Reset from wherever the fuzzing left A, then the same legal sequence */
    G.op = "legal sequence after fmi2Reset";
    if (good(w_reset(A))) {
        seq_run(A, &S, &r2);
        rec_compare(&r1, 0, &r2, 0, "after fmi2Reset vs fresh", A_lib);
    }
    pool_clear(&P);

    /* 4. a second fresh instance: the same record */
    G.op = "legal sequence (second fresh instance)";
    B = instantiate_ok(A_lib, "B", 0);
    if (B != NULL) {
        rec_free(&r2);
        seq_run(B, &S, &r2);
        rec_compare(&r1, 0, &r2, 0, "second fresh instance vs first", A_lib);

        /* 6. state round trip on B: save at step k, run on, restore, run the tail again;
         *    and through serialized bytes in a fresh instance */
        G.op = "state round trip";
        if (good(w_reset(B))) {
            int k = (int)rbelow(&R, (uint32_t)S.nsteps);
            fmi2FMUstate saved = NULL, copy = NULL;
            size_t size = 0, off = rec_offset(A_lib, k);
            unsigned char *bytes = NULL;
            rec_t tail = {0};
            rec_free(&r3);
            seq_init(B, &S, &r3);
            for (int j = 0; j < k; j++) seq_step(B, &S, j, &r3);
            legal(w_getstate(B, &saved, 0, 0), "fmi2GetFMUstate", B);
            {
                snap_t snap = {0, 0.0, NULL, 0};
                long e0;
                fmi2Status st;
                snap_take(&snap, B);
                e0 = B->log.n_err;
                st = A_lib->SerializedFMUstateSize(B->c, saved, &size);
                check_call(B, st, S_GOOD, e0, "fmi2SerializedFMUstateSize");
                if (good(st) && size > 0 && size < (1u << 24)) {
                    bytes = (unsigned char *)xcalloc(size, 1);
                    e0 = B->log.n_err;
                    st = A_lib->SerializeFMUstate(B->c, saved, (fmi2Byte *)bytes, size);
                    check_call(B, st, S_GOOD, e0, "fmi2SerializeFMUstate");
                    if (good(st)) check_layout(A_lib, bytes, size);
                }
                for (int j = k; j < S.nsteps; j++) seq_step(B, &S, j, &r3);
                rec_compare(&r1, 0, &r3, 0, "run with fmi2GetFMUstate/serialize midway", A_lib);
                w_setstate(B, NULL, NULL); /* refused */
                {
                    state_t tmp = {A_lib, saved, snap};
                    legal(w_setstate(B, &tmp, NULL), "fmi2SetFMUstate(saved)", B);
                }
                for (int j = k; j < S.nsteps; j++) seq_step(B, &S, j, &tail);
                rec_compare(&r1, off, &tail, 0, "tail after fmi2SetFMUstate", A_lib);
                if (bytes != NULL) {
                    inst_t *C = instantiate_ok(A_lib, "C", 0);
                    if (C != NULL) {
                        rec_t tail2 = {0};
                        e0 = C->log.n_err;
                        st = A_lib->DeSerializeFMUstate(C->c, (const fmi2Byte *)bytes, size, &copy);
                        check_call(C, st, S_GOOD, e0, "fmi2DeSerializeFMUstate (fresh instance)");
                        if (good(st) && copy != NULL) {
                            state_t tmp = {A_lib, copy, snap};
                            legal(w_setstate(C, &tmp, NULL), "fmi2SetFMUstate(deserialized)", C);
                            for (int j = k; j < S.nsteps; j++) seq_step(C, &S, j, &tail2);
                            rec_compare(&r1, off, &tail2, 0, "tail after deserialize in a fresh instance", A_lib);
                            e0 = C->log.n_err;
                            st = A_lib->FreeFMUstate(C->c, &copy);
                            check_call(C, st, S_GOOD, e0, "fmi2FreeFMUstate(deserialized)");
                        }
                        rec_free(&tail2);
                        free_instance(C);
                    }
                }
                free(snap.val);
            }
            {
                long e0 = B->log.n_err;
                fmi2Status st = A_lib->FreeFMUstate(B->c, &saved);
                check_call(B, st, S_GOOD, e0, "fmi2FreeFMUstate(saved)");
                e0 = B->log.n_err;
                st = A_lib->FreeFMUstate(B->c, &saved); /* twice: saved is NULL now */
                check_call(B, st, S_GOOD, e0, "fmi2FreeFMUstate(saved) a second time");
            }
            free(bytes);
            rec_free(&tail);
        }
        free_instance(B);
    }

    /* 5. interleaved: two instances of this FMU (S and S2) and one of the other FMU (S3) */
    G.op = "interleaved instances";
    make_seq(&R, A_lib, &S2);
    memset(&S3, 0, sizeof S3);
    if (B_lib) make_seq(&R, B_lib, &S3);
    {
        inst_t *X = instantiate_ok(A_lib, "X", 0), *Y = instantiate_ok(A_lib, "Y", 0);
        inst_t *Z = B_lib ? instantiate_ok(B_lib, "Z", 0) : NULL;
        rec_t rx = {0}, ry = {0}, rz = {0}, sy = {0}, sz = {0};
        int nmax = S.nsteps;
        if (X && Y && (Z || !B_lib)) {
            if (S2.nsteps > nmax) nmax = S2.nsteps;
            if (B_lib && S3.nsteps > nmax) nmax = S3.nsteps;
            seq_init(Y, &S2, &ry);
            if (Z) seq_init(Z, &S3, &rz);
            seq_init(X, &S, &rx);
            for (int k = 0; k < nmax; k++) {
                if (k < S2.nsteps) seq_step(Y, &S2, k, &ry);
                if (k < S.nsteps) seq_step(X, &S, k, &rx);
                if (Z && k < S3.nsteps) seq_step(Z, &S3, k, &rz);
            }
            rec_compare(&r1, 0, &rx, 0, "interleaved vs alone", A_lib);
            /* the solo runs of S2 and S3, on instance X after a reset and a fresh one */
            if (good(w_reset(X))) {
                seq_run(X, &S2, &sy);
                rec_compare(&sy, 0, &ry, 0, "interleaved (second sequence) vs alone", A_lib);
            }
            if (Z) {
                inst_t *W = instantiate_ok(B_lib, "W", 0);
                if (W) {
                    seq_run(W, &S3, &sz);
                    rec_compare(&sz, 0, &rz, 0, "interleaved (other FMU) vs alone", B_lib);
                    free_instance(W);
                }
            }
        }
        free_instance(X);
        free_instance(Y);
        free_instance(Z);
        rec_free(&rx);
        rec_free(&ry);
        rec_free(&rz);
        rec_free(&sy);
        rec_free(&sz);
    }
    free_seq(&S2);
    free_seq(&S3);

done:
    pool_clear(&P);
    free_seq(&S);
    rec_free(&r1);
    rec_free(&r2);
    rec_free(&r3);
    return G.case_failures == fail0;
}

/* ------------------------------------------------------------------------------------------- */
/* --refusals: fmi2Instantiate must refuse, without crashing                                  */

typedef struct {
    const char *what, *name;
    fmi2Type type;
    const char *guid;
    int null_cb;
} refusal_t;

static int add_refusal(refusal_t *c, int n, const char *what, const char *name, fmi2Type type, const char *guid,
                       int null_cb) {
    c[n].what = what;
    c[n].name = name;
    c[n].type = type;
    c[n].guid = guid;
    c[n].null_cb = null_cb;
    return n + 1;
}

static int refusals(lib_t *L, const lib_t *other, long *passed, long *failed) {
    static char flipped[300], truncated[300], extended[300], upper[300], g[300];
    refusal_t cases[16];
    int n = 0;
    size_t len = strlen(L->guid);
    snprintf(flipped, sizeof flipped, "%s", L->guid);
    flipped[len / 2] ^= 0x01;
    snprintf(truncated, sizeof truncated, "%.*s", (int)(len > 0 ? len - 1 : 0), L->guid);
    snprintf(extended, sizeof extended, "%sx", L->guid);
    snprintf(upper, sizeof upper, "%s", L->guid);
    for (size_t i = 0; i < len; i++)
        if (upper[i] >= 'a' && upper[i] <= 'z') upper[i] = (char)(upper[i] - 'a' + 'A');
    snprintf(g, sizeof g, "%s", other ? other->guid : "{00000000-0000-0000-0000-000000000000}");
    n = add_refusal(cases, n, "wrong GUID (one bit flipped)", "r", fmi2CoSimulation, flipped, 0);
    n = add_refusal(cases, n, "wrong GUID (truncated)", "r", fmi2CoSimulation, truncated, 0);
    n = add_refusal(cases, n, "wrong GUID (extended)", "r", fmi2CoSimulation, extended, 0);
    n = add_refusal(cases, n, "wrong GUID (the other FMU's)", "r", fmi2CoSimulation, g, 0);
    n = add_refusal(cases, n, "wrong GUID (printf directives)", "r", fmi2CoSimulation, "%s%s%n%p%x%d", 0);
    n = add_refusal(cases, n, "empty GUID", "r", fmi2CoSimulation, "", 0);
    n = add_refusal(cases, n, "NULL GUID", "r", fmi2CoSimulation, NULL, 0);
    n = add_refusal(cases, n, "model exchange", "r", fmi2ModelExchange, L->guid, 0);
    n = add_refusal(cases, n, "invalid fmuType 7", "r", (fmi2Type)7, L->guid, 0);
    n = add_refusal(cases, n, "NULL callback functions", "r", fmi2CoSimulation, L->guid, 1);
    n = add_refusal(cases, n, "NULL instance name", NULL, fmi2CoSimulation, L->guid, 0);
    if (strcmp(upper, L->guid) != 0)
        n = add_refusal(cases, n, "wrong GUID (upper case)", "r", fmi2CoSimulation, upper, 0);
    for (int k = 0; k < n; k++) {
        inst_t *I = inst_new(L, cases[k].name ? cases[k].name : "?");
        long f0 = G.case_failures;
        G.op = cases[k].what;
        G.op_no = k;
        if (cases[k].name == NULL) I->log.expect_name = NULL;
        I->c = L->Instantiate(cases[k].name, cases[k].type, cases[k].guid, "file:///tmp",
                              cases[k].null_cb ? NULL : &I->cb, fmi2False, fmi2False);
        G.calls++;
        if (I->c != NULL) {
            failf("fmi2Instantiate accepted: %s", cases[k].what);
            L->FreeInstance(I->c);
            I->c = NULL;
        } else if (!cases[k].null_cb && I->log.n_err == 0) {
            failf("fmi2Instantiate refused (%s) without an error message", cases[k].what);
        }
        inst_delete(I);
        if (G.case_failures == f0) (*passed)++; else (*failed)++;
    }
    {
        /* and the right arguments still work */
        long f0 = G.case_failures;
        inst_t *I;
        G.op = "valid instantiate";
        I = instantiate_ok(L, "ok", 1);
        if (I) {
            probe(I);
            free_instance(I);
        }
        if (G.case_failures == f0) (*passed)++; else (*failed)++;
    }
    return 0;
}

/* ------------------------------------------------------------------------------------------- */
/* --leak: cycles of the normal life and the error paths                                        */

static void leak_cycle(lib_t *L, long k) {
    rng_t R = {(uint64_t)k * 7919u + 17u};
    seq_t S;
    rec_t rec = {0};
    inst_t *I;
    char name[64];
    snprintf(name, sizeof name, "leak%ld", k);
    make_seq(&R, L, &S);
    S.nsteps = 3;
    /* error paths of fmi2Instantiate */
    {
        inst_t *J = inst_new(L, "bad");
        J->log.expect_name = NULL; /* one of them has no name */
        J->c = L->Instantiate("bad", fmi2CoSimulation, "{not-the-guid}", "", &J->cb, fmi2False, fmi2False);
        if (J->c) { failf("wrong GUID accepted"); L->FreeInstance(J->c); }
        J->c = L->Instantiate("bad", fmi2ModelExchange, L->guid, "", &J->cb, fmi2False, fmi2True);
        if (J->c) { failf("model exchange accepted"); L->FreeInstance(J->c); }
        J->c = L->Instantiate(NULL, fmi2CoSimulation, L->guid, "", &J->cb, fmi2False, fmi2False);
        if (J->c) { failf("NULL name accepted"); L->FreeInstance(J->c); }
        J->c = L->Instantiate("bad", fmi2CoSimulation, L->guid, "", NULL, fmi2False, fmi2False);
        if (J->c) { failf("NULL callbacks accepted"); L->FreeInstance(J->c); }
        G.calls += 4;
        inst_delete(J);
    }
    I = instantiate_ok(L, name, k % 5 == 0);
    if (I == NULL) goto out;
    /* refused setReal: NaN, out of range, unknown value reference */
    if (L->n_settable) {
        fmi2ValueReference vr[2] = {L->settable[k % L->n_settable], (fmi2ValueReference)L->n};
        double bad[2] = {NAN, 1.0};
        w_setreal(I, vr, 1, bad);
        w_setreal(I, vr, 2, bad + 1);
        bad[0] = -INFINITY;
        w_setreal(I, vr, 1, bad);
    }
    w_dostep(I, 0.0, 1e-3, 0); /* illegal here */
    seq_init(I, &S, &rec);
    for (int j = 0; j < S.nsteps; j++) seq_step(I, &S, j, &rec);
    {
        fmi2FMUstate s = NULL, d = NULL;
        size_t size = 0;
        unsigned char *bytes;
        w_getstate(I, &s, 0, 0);
        w_getstate(I, &s, 0, 0); /* into the existing one */
        if (s && good(L->SerializedFMUstateSize(I->c, s, &size)) && size > 8 && size < (1u << 24)) {
            bytes = (unsigned char *)xcalloc(size, 1);
            L->SerializeFMUstate(I->c, s, (fmi2Byte *)bytes, size);
            L->DeSerializeFMUstate(I->c, (const fmi2Byte *)bytes, size, &d);      /* new */
            L->DeSerializeFMUstate(I->c, (const fmi2Byte *)bytes, size, &d);      /* into existing */
            bytes[size / 2] ^= 0x10;
            if (L->DeSerializeFMUstate(I->c, (const fmi2Byte *)bytes, size, &d) != fmi2Error)
                failf("corrupted state accepted");                                /* refused, into existing */
            {
                fmi2FMUstate e = NULL;
                if (L->DeSerializeFMUstate(I->c, (const fmi2Byte *)bytes, size - 3, &e) != fmi2Error || e != NULL)
                    failf("truncated state accepted");                            /* refused, new */
            }
            G.calls += 5;
            free(bytes);
        }
        if (s) L->SetFMUstate(I->c, s);
        L->FreeFMUstate(I->c, &s);
        L->FreeFMUstate(I->c, &d);
        L->FreeFMUstate(I->c, &d); /* twice */
        G.calls += 4;
    }
    w_terminate(I);
    w_reset(I);
    /* error path of a step: inputs at the edge of their range, then a step (refused or not) */
    if (good(w_enter(I))) {
        double *big = (double *)xcalloc(L->n_inputs, sizeof(double));
        for (size_t i = 0; i < L->n_inputs; i++) big[i] = L->v[L->inputs[i]].max;
        w_setreal(I, L->inputs, L->n_inputs, big);
        if (good(w_exit(I))) w_dostep(I, I->time, 1e-3, 0);
        free(big);
    }
    if (k % 2) free_instance(I);
    else {
        w_reset(I);
        free_instance(I);
    }
out:
    rec_free(&rec);
    free_seq(&S);
}

/* ------------------------------------------------------------------------------------------- */
/* --canary: prove that the sanitizers report here                                              */

static int canary(const char *what) {
    if (strcmp(what, "asan") == 0) {
        static char *volatile p;
        volatile size_t n = 9;
        p = (char *)malloc(8);
        memset(p, 1, n); /* heap-buffer-overflow (through the memset interceptor) */
        free(p);
        return 0;
    }
    if (strcmp(what, "ubsan") == 0) {
        volatile int x = INT32_MAX;
        x = x + 1; /* signed integer overflow */
        return x == 0;
    }
    if (strcmp(what, "leak") == 0) {
        void *volatile p = malloc(4242);
        p = NULL;
        (void)p;
        return 0;
    }
    fatal("--canary asan|ubsan|leak");
    return 2;
}

/* ------------------------------------------------------------------------------------------- */

int main(int argc, char **argv) {
    long cases = 100, only = -1, leak = 0;
    int ops = 0, do_refusals = 0, i;
    const char *metas[2] = {NULL, NULL};
    int n_meta = 0;
    lib_t *L, *O = NULL;
    long passed = 0, failed = 0;
    setvbuf(stdout, NULL, _IOLBF, 0);
    for (i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--cases") == 0 && i + 1 < argc) cases = strtol(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--seed") == 0 && i + 1 < argc) G.seed = strtoull(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--case") == 0 && i + 1 < argc) only = strtol(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--ops") == 0 && i + 1 < argc) ops = (int)strtol(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--leak") == 0 && i + 1 < argc) leak = strtol(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--refusals") == 0) do_refusals = 1;
        else if (strcmp(argv[i], "--verbose") == 0) G.verbose = 1;
        else if (strcmp(argv[i], "--canary") == 0 && i + 1 < argc) return canary(argv[++i]);
        else if (argv[i][0] != '-' && n_meta < 2) metas[n_meta++] = argv[i];
        else fatal("usage: fmu_fuzz [--cases N] [--seed S] [--case K] [--ops N] [--verbose] [--refusals | --leak N] "
                   "primary.meta [other.meta] | --canary asan|ubsan|leak");
    }
    if (n_meta == 0) fatal("no meta file given");
    L = load_lib(metas[0]);
    if (n_meta > 1) O = load_lib(metas[1]);
    if (strcmp(L->GetVersion(), "2.0") != 0) failf("fmi2GetVersion = \"%s\"", L->GetVersion());
    if (strcmp(L->GetTypesPlatform(), "default") != 0) failf("fmi2GetTypesPlatform = \"%s\"", L->GetTypesPlatform());

    if (do_refusals) {
        G.case_no = 0;
        refusals(L, O, &passed, &failed);
        printf("refusals %s: %ld passed, %ld failed\n", L->id, passed, failed);
    } else if (leak > 0) {
        for (long k = 0; k < leak; k++) {
            long f0 = G.case_failures;
            G.case_no = k;
            G.op = "leak cycle";
            leak_cycle(L, k);
            if (O) leak_cycle(O, k);
            if (G.case_failures == f0) passed++; else failed++;
        }
        printf("leak %s%s%s: %ld cycles, %ld passed, %ld failed (%ld calls; LeakSanitizer reports at exit)\n", L->id,
               O ? " + " : "", O ? O->id : "", leak, passed, failed, G.calls);
    } else {
        double slowest = 0.0;
        long slowest_case = -1;
        for (long k = 0; k < cases; k++) {
            clock_t c0;
            double dt;
            if (only >= 0 && k != only) continue;
            c0 = clock();
            if (run_case(L, O, G.seed, k, ops)) passed++;
            else failed++;
            dt = (double)(clock() - c0) / CLOCKS_PER_SEC;
            if (dt > slowest) slowest = dt, slowest_case = k;
            G.printed = failed > 3 ? MAX_PRINTED : 0; /* keep the report short */
        }
        printf("fuzz %s%s%s seed %" PRIu64 ": %ld passed, %ld failed (%ld calls; slowest case %ld: %.2f s CPU)\n",
               L->id, O ? " with " : "", O ? O->id : "", G.seed, passed, failed, G.calls, slowest_case, slowest);
    }
    free_lib(L);
    free_lib(O);
    return failed == 0 && G.case_failures == 0 ? 0 : 1;
}
