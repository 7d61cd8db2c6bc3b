/* N closed loops at once, one per thread, each with its own instances of both FMUs (loaded from
 * the same two shared libraries): what an importer that steps its slaves on a worker pool does
 * (FMI allows instances of one FMU to be used from different threads at once). The loop is
 * closed_loop.c's, included here; each library is loaded once, before the threads start, as an
 * importer loads an FMU once for all its instances. First one loop alone (the reference), then the N threads,
 * released together by a barrier; every thread's trajectory must equal the reference bit for bit.
 *
 *   threaded_loop [--canary] N FMI PLANT_LIB PLANT_TOKEN CTRL_LIB CTRL_TOKEN STEPS H EVERY VR...
 *
 * Prints "N threads: K rows each, E equal to the single-threaded run, D differ"; exit status 0
 * when all N are equal, 1 otherwise or when an FMI call failed, 2 on bad usage. --canary adds a
 * deliberate data race (an unsynchronised counter of the rows of every thread), so that a
 * ThreadSanitizer build shows it reports here. Built with -fsanitize=thread against a
 * ThreadSanitizer build of the FMUs (build_fmus.py --sanitize thread) by tests/test_threads.py. */
#define _POSIX_C_SOURCE 200809L /* pthread barriers */
#define CLOSED_LOOP_NO_MAIN
#include "closed_loop.c"

#include <pthread.h>

enum { ROW = 7 }; /* t and the 6 values of a row */

typedef struct {
    double *rows;
    long n, cap;
} trace;

static long canary_rows; /* --canary: every thread adds to it, unsynchronised */

typedef struct {
    int fmi;
    lib_t plant_lib, ctrl_lib; /* loaded once, before the threads */
    const char *plant_token, *ctrl_token;
    long steps, every;
    double h;
    const unsigned *vr;
    int canary;
    pthread_barrier_t *start;
    trace tr;
    int ok;
} job;

static void keep_row(void *ctx, double t, const double *row) {
    job *j = ctx;
    if (j->tr.n < j->tr.cap) {
        j->tr.rows[j->tr.n * ROW] = t;
        memcpy(&j->tr.rows[j->tr.n * ROW + 1], row, 6 * sizeof *row);
    }
    j->tr.n++;
    if (j->canary) canary_rows++;
}

static void *run_job(void *arg) {
    job *j = arg;
    if (j->start != NULL) pthread_barrier_wait(j->start);
    j->ok = run_pair(j->fmi, j->plant_lib, j->plant_token, j->ctrl_lib, j->ctrl_token, j->steps, j->h, j->every, j->vr,
                     keep_row, j);
    return NULL;
}

int main(int argc, char **argv) {
    unsigned vr[N_VR];
    int canary = 0, n_threads, fmi, equal = 0, failed = 0;
    long steps, every, cap;
    double h;
    job ref, *jobs;
    pthread_t *threads;
    pthread_barrier_t start;
    lib_t plant_lib, ctrl_lib;
    if (argc > 1 && strcmp(argv[1], "--canary") == 0) {
        canary = 1;
        argv++;
        argc--;
    }
    if (argc != 10 + N_VR) {
        fprintf(stderr, "usage: threaded_loop [--canary] N FMI PLANT_LIB PLANT_TOKEN CTRL_LIB CTRL_TOKEN STEPS H EVERY "
                        "VR x%d\n", N_VR);
        return 2;
    }
    n_threads = atoi(argv[1]);
    fmi = atoi(argv[2]);
    steps = atol(argv[7]);
    h = strtod(argv[8], NULL);
    every = atol(argv[9]);
    for (int i = 0; i < N_VR; i++) vr[i] = (unsigned)strtoul(argv[10 + i], NULL, 10);
    if (n_threads < 1 || n_threads > 256 || (fmi != 2 && fmi != 3) || steps <= 0 || !(h > 0.0) || every <= 0) return 2;
    cap = steps / every + 2;
    plant_lib = open_lib(argv[3], "plant");
    ctrl_lib = open_lib(argv[5], "controller");
    if (plant_lib == NULL || ctrl_lib == NULL) return 1;
    jobs = calloc((size_t)n_threads + 1, sizeof *jobs);
    threads = calloc((size_t)n_threads, sizeof *threads);
    if (jobs == NULL || threads == NULL) return 1;
    for (int i = 0; i <= n_threads; i++) {
        job *j = i == n_threads ? &ref : &jobs[i];
        *j = (job){fmi, plant_lib, ctrl_lib, argv[4], argv[6], steps, every, h, vr, canary && i < n_threads,
                   i < n_threads ? &start : NULL,
                   {calloc((size_t)cap * ROW, sizeof(double)), 0, cap}, 0};
        if (j->tr.rows == NULL) return 1;
    }
    run_job(&ref); /* the single-threaded run, in this thread, before any other */
    if (!ref.ok) return 1;
    pthread_barrier_init(&start, NULL, (unsigned)n_threads);
    for (int i = 0; i < n_threads; i++) {
        if (pthread_create(&threads[i], NULL, run_job, &jobs[i]) != 0) {
            fprintf(stderr, "cannot start thread %d\n", i);
            return 1;
        }
    }
    for (int i = 0; i < n_threads; i++) pthread_join(threads[i], NULL);
    pthread_barrier_destroy(&start);
    for (int i = 0; i < n_threads; i++) {
        if (!jobs[i].ok) {
            failed++;
        } else if (jobs[i].tr.n == ref.tr.n &&
                   memcmp(jobs[i].tr.rows, ref.tr.rows, (size_t)(ref.tr.n < cap ? ref.tr.n : cap) * ROW * sizeof(double)) == 0) {
            equal++;
        } else {
            fprintf(stderr, "thread %d: its trajectory differs from the single-threaded run\n", i);
        }
        free(jobs[i].tr.rows);
    }
    printf("%d threads: %ld rows each, %d equal to the single-threaded run, %d differ, %d failed", n_threads, ref.tr.n,
           equal, n_threads - equal - failed, failed);
    if (canary) printf(" (canary: %ld rows counted)", canary_rows);
    printf("\n");
    free(ref.tr.rows);
    lib_close(ctrl_lib);
    lib_close(plant_lib);
    free(jobs);
    free(threads);
    return equal == n_threads ? 0 : 1;
}
