/* A small FMI importer of our own, compiled for each platform we can emulate (x86_64-linux
 * natively, x86_64-windows under Wine, aarch64-linux under qemu-user): it loads the plant's and
 * the controller's shared libraries of one FMI version, runs a short Gauss-Seidel closed loop (the
 * controller sampled with a zero-order hold, the harness's default scheme) and prints the
 * trajectory as the exact bits of each double, one row every `every` steps:
 *
 *   closed_loop FMI PLANT_LIB PLANT_TOKEN CTRL_LIB CTRL_TOKEN STEPS H EVERY VR...
 *
 * FMI is 2 or 3; the 16 value references: plant u_P[1..2] q[1..2] I_P[1..2], controller q[1..2]
 * I_P[1..2] q_d[1..2] q_d_dot[1..2] u_P[1..2]. The reference is q_d(t) = q_d0 + c t^2 (no libm in
 * the importer: only the FMUs' own arithmetic and libm can differ between platforms).
 * Exit status 0 on success, 1 when an FMI call failed (with a message on stderr), 2 on bad usage.
 * tests/c/threaded_loop.c includes this file (CLOSED_LOOP_NO_MAIN) to run the same loop in threads. */
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"

#ifdef _WIN32
#include <windows.h>
typedef HMODULE lib_t;
static lib_t lib_open(const char *path) { return LoadLibraryA(path); }
static void *lib_sym(lib_t lib, const char *name) { return (void *)(uintptr_t)GetProcAddress(lib, name); }
static void lib_close(lib_t lib) { FreeLibrary(lib); }
#else
#include <dlfcn.h>
typedef void *lib_t;
static lib_t lib_open(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
static void *lib_sym(lib_t lib, const char *name) { return dlsym(lib, name); }
static void lib_close(lib_t lib) { dlclose(lib); }
#endif

enum { P_U1, P_U2, P_Q1, P_Q2, P_I1, P_I2, C_Q1, C_Q2, C_I1, C_I2, C_QD1, C_QD2, C_QDD1, C_QDD2, C_U1, C_U2, N_VR };

/* One loaded FMU of either version behind the few calls the loop needs. */
typedef struct {
    int fmi;
    lib_t lib;
    void *inst;
    const char *what;
    /* FMI 2.0 */
    fmi2InstantiateTYPE *i2;
    fmi2SetupExperimentTYPE *setup2;
    fmi2EnterInitializationModeTYPE *enter2;
    fmi2ExitInitializationModeTYPE *exit2;
    fmi2GetRealTYPE *get2;
    fmi2SetRealTYPE *set2;
    fmi2DoStepTYPE *step2;
    fmi2TerminateTYPE *term2;
    fmi2FreeInstanceTYPE *free2;
    /* FMI 3.0 */
    fmi3InstantiateCoSimulationTYPE *i3;
    fmi3EnterInitializationModeTYPE *enter3;
    fmi3ExitInitializationModeTYPE *exit3;
    fmi3GetFloat64TYPE *get3;
    fmi3SetFloat64TYPE *set3;
    fmi3DoStepTYPE *step3;
    fmi3TerminateTYPE *term3;
    fmi3FreeInstanceTYPE *free3;
} fmu;

static void logger2(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                 fmi2String message, ...) {
    (void)env;
    if (status >= fmi2Warning) fprintf(stderr, "[%s] %d %s: %s\n", name, (int)status, category, message);
}

static void logger3(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    if (status >= fmi3Warning) fprintf(stderr, "[%s] %d %s: %s\n", (const char *)env, (int)status, category, message);
}

static void *need(fmu *f, const char *name, int *ok) {
    void *p = lib_sym(f->lib, name);
    if (p == NULL) {
        fprintf(stderr, "%s: no symbol %s\n", f->what, name);
        *ok = 0;
    }
    return p;
}

#define NEED(f, field, type, name) (f)->field = (type *)need((f), (name), &ok)

static const fmi2CallbackFunctions CALLBACKS2 = {logger2, calloc, free, NULL, NULL};

/* An instance of the FMU whose library is lib (loaded once for all its instances, as importers do). */
static int load(fmu *f, int fmi, lib_t lib, const char *token, const char *what) {
    int ok = 1;
    memset(f, 0, sizeof *f);
    f->fmi = fmi;
    f->what = what;
    f->lib = lib;
    if (fmi == 2) {
        NEED(f, i2, fmi2InstantiateTYPE, "fmi2Instantiate");
        NEED(f, setup2, fmi2SetupExperimentTYPE, "fmi2SetupExperiment");
        NEED(f, enter2, fmi2EnterInitializationModeTYPE, "fmi2EnterInitializationMode");
        NEED(f, exit2, fmi2ExitInitializationModeTYPE, "fmi2ExitInitializationMode");
        NEED(f, get2, fmi2GetRealTYPE, "fmi2GetReal");
        NEED(f, set2, fmi2SetRealTYPE, "fmi2SetReal");
        NEED(f, step2, fmi2DoStepTYPE, "fmi2DoStep");
        NEED(f, term2, fmi2TerminateTYPE, "fmi2Terminate");
        NEED(f, free2, fmi2FreeInstanceTYPE, "fmi2FreeInstance");
        if (!ok) return 0;
        f->inst = f->i2(what, fmi2CoSimulation, token, "", &CALLBACKS2, fmi2False, fmi2False);
    } else {
        NEED(f, i3, fmi3InstantiateCoSimulationTYPE, "fmi3InstantiateCoSimulation");
        NEED(f, enter3, fmi3EnterInitializationModeTYPE, "fmi3EnterInitializationMode");
        NEED(f, exit3, fmi3ExitInitializationModeTYPE, "fmi3ExitInitializationMode");
        NEED(f, get3, fmi3GetFloat64TYPE, "fmi3GetFloat64");
        NEED(f, set3, fmi3SetFloat64TYPE, "fmi3SetFloat64");
        NEED(f, step3, fmi3DoStepTYPE, "fmi3DoStep");
        NEED(f, term3, fmi3TerminateTYPE, "fmi3Terminate");
        NEED(f, free3, fmi3FreeInstanceTYPE, "fmi3FreeInstance");
        if (!ok) return 0;
        f->inst = f->i3(what, token, "", fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0, (void *)what, logger3, NULL);
    }
    if (f->inst == NULL) fprintf(stderr, "%s: instantiation failed\n", what);
    return f->inst != NULL;
}

static int check(int status, const fmu *f, const char *call) {
    if (status == 0) return 1;
    fprintf(stderr, "%s: %s returned %d\n", f->what, call, status);
    return 0;
}

static int enter_init(fmu *f) {
    if (f->fmi == 2)
        return check(f->setup2(f->inst, fmi2False, 0.0, 0.0, fmi2False, 0.0), f, "SetupExperiment") &&
               check(f->enter2(f->inst), f, "EnterInitializationMode");
    return check(f->enter3(f->inst, fmi3False, 0.0, 0.0, fmi3False, 0.0), f, "EnterInitializationMode");
}

static int exit_init(fmu *f) {
    return f->fmi == 2 ? check(f->exit2(f->inst), f, "ExitInitializationMode")
                       : check(f->exit3(f->inst), f, "ExitInitializationMode");
}

static int get(fmu *f, const unsigned *vr, size_t n, double *v) {
    return f->fmi == 2 ? check(f->get2(f->inst, vr, n, v), f, "GetReal")
                       : check(f->get3(f->inst, vr, n, v, n), f, "GetFloat64");
}

static int set(fmu *f, const unsigned *vr, size_t n, const double *v) {
    return f->fmi == 2 ? check(f->set2(f->inst, vr, n, v), f, "SetReal")
                       : check(f->set3(f->inst, vr, n, v, n), f, "SetFloat64");
}

static int step(fmu *f, double t, double h) {
    if (f->fmi == 2) return check(f->step2(f->inst, t, h, fmi2True), f, "DoStep");
    {
        fmi3Boolean ev = fmi3False, term = fmi3False, early = fmi3False;
        fmi3Float64 last = 0.0;
        if (!check(f->step3(f->inst, t, h, fmi3True, &ev, &term, &early, &last), f, "DoStep")) return 0;
        if (ev || term || early || last != t + h) {
            fprintf(stderr, "%s: DoStep out-arguments %d %d %d %.17g\n", f->what, ev, term, early, last);
            return 0;
        }
    }
    return 1;
}

static void unload(fmu *f) {
    if (f->inst != NULL) {
        if (f->fmi == 2) {
            f->term2(f->inst);
            f->free2(f->inst);
        } else {
            f->term3(f->inst);
            f->free3(f->inst);
        }
    }
}

static lib_t open_lib(const char *path, const char *what) {
    lib_t lib = lib_open(path);
    if (lib == NULL) fprintf(stderr, "%s: cannot load %s\n", what, path);
    return lib;
}

/* the controller's inputs at time t from the plant's outputs y = [q1 q2 I1 I2] */
static void controller_inputs(double t, const double y[4], double in[8]) {
    static const double qd0[2] = {1.0471975511965976, -0.7853981633974483}; /* 60, -45 deg */
    static const double c[2] = {2.0, -1.5};
    in[0] = y[0];
    in[1] = y[1];
    in[2] = y[2];
    in[3] = y[3];
    for (int i = 0; i < 2; i++) {
        in[4 + i] = qd0[i] + c[i] * t * t;
        in[6 + i] = 2.0 * c[i] * t;
    }
}

/* One closed loop of `steps` steps of h; emit(ctx, t, row) every `every` steps and at the end,
 * row = [q1 q2 I1 I2 u1 u2]. 1 on success, 0 when an FMI call failed (message on stderr). */
typedef void emit_fn(void *ctx, double t, const double *row);

static int run_pair(int fmi, lib_t plant_lib, const char *plant_token, lib_t ctrl_lib, const char *ctrl_token,
                    long steps, double h, long every, const unsigned *vr, emit_fn *emit, void *ctx) {
    fmu plant, ctrl;
    double t = 0.0, y[4], in[8], u[2], row[6];
    int ok = 0;
    memset(&plant, 0, sizeof plant);
    memset(&ctrl, 0, sizeof ctrl);
    if (!load(&plant, fmi, plant_lib, plant_token, "plant") || !load(&ctrl, fmi, ctrl_lib, ctrl_token, "controller"))
        goto done;
    /* initialisation: the plant's outputs depend on no input, the controller's u_P on its inputs */
    if (!enter_init(&plant) || !enter_init(&ctrl)) goto done;
    if (!get(&plant, &vr[P_Q1], 4, y)) goto done;
    controller_inputs(t, y, in);
    if (!set(&ctrl, &vr[C_Q1], 8, in) || !get(&ctrl, &vr[C_U1], 2, u) || !set(&plant, &vr[P_U1], 2, u)) goto done;
    if (!exit_init(&plant) || !exit_init(&ctrl)) goto done;
    for (long k = 0; k <= steps; k++) {
        if (!get(&plant, &vr[P_Q1], 4, y)) goto done;
        controller_inputs(t, y, in);
        if (!set(&ctrl, &vr[C_Q1], 8, in) || !get(&ctrl, &vr[C_U1], 2, u)) goto done;
        if (k % every == 0 || k == steps) {
            memcpy(row, y, sizeof y);
            memcpy(row + 4, u, sizeof u);
            emit(ctx, t, row);
        }
        if (k == steps) break;
        if (!set(&plant, &vr[P_U1], 2, u) || !step(&plant, t, h) || !step(&ctrl, t, h)) goto done;
        t = (double)(k + 1) * h;
    }
    ok = 1;
done:
    unload(&ctrl);
    unload(&plant);
    return ok;
}

#ifndef CLOSED_LOOP_NO_MAIN
static void print_bits(double t, const double *v, size_t n) {
    uint64_t b;
    memcpy(&b, &t, sizeof b);
    printf("%016llx", (unsigned long long)b);
    for (size_t i = 0; i < n; i++) {
        memcpy(&b, &v[i], sizeof b);
        printf(" %016llx", (unsigned long long)b);
    }
    printf("\n");
}

static void print_row(void *ctx, double t, const double *row) {
    (void)ctx;
    print_bits(t, row, 6);
}

int main(int argc, char **argv) {
    unsigned vr[N_VR];
    long steps, every;
    double h;
    int fmi, ok;
    lib_t plant_lib, ctrl_lib;
    if (argc != 9 + N_VR) {
        fprintf(stderr, "usage: %s FMI PLANT_LIB PLANT_TOKEN CTRL_LIB CTRL_TOKEN STEPS H EVERY VR x%d\n", argv[0], N_VR);
        return 2;
    }
    fmi = atoi(argv[1]);
    steps = atol(argv[6]);
    h = strtod(argv[7], NULL);
    every = atol(argv[8]);
    for (int i = 0; i < N_VR; i++) vr[i] = (unsigned)strtoul(argv[9 + i], NULL, 10);
    if ((fmi != 2 && fmi != 3) || steps <= 0 || !(h > 0.0) || every <= 0) return 2;
    plant_lib = open_lib(argv[2], "plant");
    ctrl_lib = open_lib(argv[4], "controller");
    ok = plant_lib != NULL && ctrl_lib != NULL &&
         run_pair(fmi, plant_lib, argv[3], ctrl_lib, argv[5], steps, h, every, vr, print_row, NULL);
    if (ctrl_lib != NULL) lib_close(ctrl_lib);
    if (plant_lib != NULL) lib_close(plant_lib);
    fflush(stdout);
    return ok ? 0 : 1;
}
#endif
