/* The physical limit for benchmarks/evaluator.py: one candidate of the paper's problem as
 * hand-written C, the law compiled into the right-hand side.
 *
 * The same computation as workers/kernel.py for two oscillators: Dormand–Prince 5(4)
 * with scipy RK45's step-size control (RMS norm scaled by atol + max(|y|, |y_new|) rtol,
 * safety 0.9, factors in [0.2, 10], no growth after a rejection, Hairer's initial step),
 * Shampine's dense output at the samples, then the observed frequencies and amplitudes of
 * crystalbox.frequency. Same operation order as the kernel, so the right-hand-side calls
 * can be compared one for one.
 *
 * Same rounding too: where cc and LLVM contract a*b + c*d into different fused
 * multiply-adds, the code below spells out LLVM's choice with fma() (the kernel's assembly
 * fuses the second product in the right-hand side's (alpha - alpha_beta x^2) v + b u and in
 * the error estimate, whose first coefficient is negative; everywhere else it fuses what cc
 * fuses). With these two, every state sample of the kernel and of this program is the same
 * double (checked over the first 20 time units of -xdot0, k, exp(k)).
 *
 * Built by the benchmark with `cc -O3 -march=native -ffp-contract=fast` (the kernel is
 * compiled by LLVM for the host CPU with contraction allowed). Input on stdin, numbers
 * separated by white space:
 *   law repeats omega0 omega1 alpha0 alpha1 alpha_beta0 alpha_beta1 actuator0 actuator1
 *   linear[2][4] y0[4] t0 t_end n_samples rtol atol max_steps min_step max_abs_state
 *   robust transient_start amplitude_threshold window_start
 * (omega0, omega1 are read and ignored: the frequencies are in `linear`.) Output, one line
 * per law run: status steps rhs_calls omega0 omega1 amplitude0 amplitude1 and the median
 * seconds of `repeats` runs. A negative `law` runs every law, 0 to LAW_COUNT - 1, in turn.
 *
 * The law is a hook. Built as is, law 0 is -xdot0 and law 1 is
 * cos(exp(xdot1 + cos(cos(xdot0)))). Built with -DLAW_HEADER='"laws.h"', that header
 * defines LAW_COUNT and `static inline double law_value(int law, const double *y)` (y is
 * x0 x1 xdot0 xdot1); benchmarks/evaluator.py generates one from crystalbox's token lists.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

enum { SUCCESS = 0, NON_FINITE = 1, STATE_BOUND = 2, MAX_STEPS = 3, STEP_COLLAPSE = 4 };
enum { DIM = 4, N = 2, PACE_CHECK = 1000 };

static int law;
static double alpha[N], alpha_beta[N], actuator[N], linear[N][DIM];

static const double A21 = 1.0 / 5;
static const double A31 = 3.0 / 40, A32 = 9.0 / 40;
static const double A41 = 44.0 / 45, A42 = -56.0 / 15, A43 = 32.0 / 9;
static const double A51 = 19372.0 / 6561, A52 = -25360.0 / 2187, A53 = 64448.0 / 6561, A54 = -212.0 / 729;
static const double A61 = 9017.0 / 3168, A62 = -355.0 / 33, A63 = 46732.0 / 5247, A64 = 49.0 / 176,
                    A65 = -5103.0 / 18656;
static const double B1 = 35.0 / 384, B3 = 500.0 / 1113, B4 = 125.0 / 192, B5 = -2187.0 / 6784, B6 = 11.0 / 84;
static const double E1 = -71.0 / 57600, E3 = 71.0 / 16695, E4 = -71.0 / 1920, E5 = 17253.0 / 339200,
                    E6 = -22.0 / 525, E7 = 1.0 / 40;
static const double P[7][4] = {
    {1.0, -8048581381.0 / 2820520608, 8663915743.0 / 2820520608, -12715105075.0 / 11282082432},
    {0.0, 0.0, 0.0, 0.0},
    {0.0, 131558114200.0 / 32700410799, -68118460800.0 / 10900136933, 87487479700.0 / 32700410799},
    {0.0, -1754552775.0 / 470086768, 14199869525.0 / 1410260304, -10690763975.0 / 1880347072},
    {0.0, 127303824393.0 / 49829197408, -318862633887.0 / 49829197408, 701980252875.0 / 199316789632},
    {0.0, -282668133.0 / 205662961, 2019193451.0 / 616988883, -1453857185.0 / 822651844},
    {0.0, 40617522.0 / 29380423, -110615467.0 / 29380423, 69997945.0 / 29380423},
};

#ifdef LAW_HEADER
#include LAW_HEADER
#else
enum { LAW_COUNT = 2 };
static inline double law_value(int law, const double *y) {
    return law == 0 ? -y[2] : cos(exp(y[3] + cos(cos(y[2]))));
}
#endif

static inline int rhs(const double *y, double *out) {
    double u = law_value(law, y);
    if (!(u - u == 0.0)) return 0;
    for (int i = 0; i < N; i++) {
        double x = y[i], v = y[N + i];
        double acc = fma(actuator[i], u, (alpha[i] - alpha_beta[i] * x * x) * v); /* LLVM's fusion, see above */
        for (int j = 0; j < DIM; j++) acc += linear[i][j] * y[j];
        out[i] = v;
        out[N + i] = acc;
    }
    return 1;
}

static double rms(const double *values, const double *scale) {
    double total = 0.0;
    for (int i = 0; i < DIM; i++) {
        double r = values[i] / scale[i];
        total += r * r;
    }
    return sqrt(total / DIM);
}

static double ulp_above(double t) {
    if (t == 0.0) return 5e-324;
    int exponent;
    frexp(fabs(t), &exponent);
    return ldexp(1.0, exponent - 53);
}

static int integrate(const double *y0, const double *ts, long n_samples, double rtol, double atol, long max_steps,
                     double min_step, double max_abs_state, double *positions, long *steps_out, long *calls_out) {
    double k1[DIM], k2[DIM], k3[DIM], k4[DIM], k5[DIM], k6[DIM], k7[DIM];
    double y[DIM], y_new[DIM], stage[DIM], error[DIM], scale[DIM], q[7];
    double t0 = ts[0], t_end = ts[n_samples - 1], span = t_end - t0;
    long steps = 0, calls = 1, next_sample = 1;
    memcpy(y, y0, sizeof y);
    for (int j = 0; j < N; j++) positions[j] = y[j];
    for (long k = 1; k < n_samples; k++)
        for (int j = 0; j < N; j++) positions[k * N + j] = NAN;
#define DONE(code) do { *steps_out = steps; *calls_out = calls; return code; } while (0)
    if (!rhs(y, k1)) DONE(NON_FINITE);
    for (int i = 0; i < DIM; i++) scale[i] = atol + fabs(y[i]) * rtol;
    double d0 = rms(y, scale), d1 = rms(k1, scale);
    double h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * d0 / d1;
    if (h0 > span) h0 = span;
    for (int i = 0; i < DIM; i++) stage[i] = y[i] + h0 * k1[i];
    calls++;
    if (!rhs(stage, k2)) DONE(NON_FINITE);
    for (int i = 0; i < DIM; i++) error[i] = k2[i] - k1[i];
    double d2 = rms(error, scale) / h0;
    double h1 = (d1 <= 1e-15 && d2 <= 1e-15) ? fmax(1e-6, h0 * 1e-3) : pow(0.01 / fmax(d1, d2), 1.0 / 5);
    double h_abs = fmin(fmin(100 * h0, h1), span);
    double t = t0;
    for (;;) {
        double spacing = 10 * ulp_above(t);
        if (h_abs < spacing) h_abs = spacing;
        int rejected = 0;
        double t_new, h;
        for (;;) {
            if (h_abs < spacing) DONE(STEP_COLLAPSE);
            t_new = t + h_abs;
            if (t_new > t_end) t_new = t_end;
            h = t_new - t;
            h_abs = fabs(h);
            int ok;
            for (int i = 0; i < DIM; i++) stage[i] = y[i] + h * (A21 * k1[i]);
            ok = rhs(stage, k2);
            if (ok) {
                for (int i = 0; i < DIM; i++) stage[i] = y[i] + h * (A31 * k1[i] + A32 * k2[i]);
                ok = rhs(stage, k3);
            }
            if (ok) {
                for (int i = 0; i < DIM; i++) stage[i] = y[i] + h * (A41 * k1[i] + A42 * k2[i] + A43 * k3[i]);
                ok = rhs(stage, k4);
            }
            if (ok) {
                for (int i = 0; i < DIM; i++)
                    stage[i] = y[i] + h * (A51 * k1[i] + A52 * k2[i] + A53 * k3[i] + A54 * k4[i]);
                ok = rhs(stage, k5);
            }
            if (ok) {
                for (int i = 0; i < DIM; i++)
                    stage[i] = y[i] + h * (A61 * k1[i] + A62 * k2[i] + A63 * k3[i] + A64 * k4[i] + A65 * k5[i]);
                ok = rhs(stage, k6);
            }
            if (ok) {
                for (int i = 0; i < DIM; i++)
                    y_new[i] = y[i] + h * (B1 * k1[i] + B3 * k3[i] + B4 * k4[i] + B5 * k5[i] + B6 * k6[i]);
                ok = rhs(y_new, k7);
            }
            calls += 6;
            if (!ok) DONE(NON_FINITE);
            for (int i = 0; i < DIM; i++) {
                error[i] = h * fma(E7, k7[i], fma(E6, k6[i], fma(E5, k5[i], fma(E4, k4[i], fma(E3, k3[i], E1 * k1[i])))));
                scale[i] = atol + fmax(fabs(y[i]), fabs(y_new[i])) * rtol;
            }
            double error_norm = rms(error, scale);
            if (!(error_norm < INFINITY)) DONE(NON_FINITE);
            if (error_norm < 1) {
                double factor = error_norm == 0 ? 10.0 : fmin(10.0, 0.9 * pow(error_norm, -0.2));
                if (rejected) factor = fmin(1.0, factor);
                h_abs *= factor;
                break;
            }
            h_abs *= fmax(0.2, 0.9 * pow(error_norm, -0.2));
            rejected = 1;
        }
        steps++;
        while (next_sample < n_samples && ts[next_sample] <= t_new) {
            double x = (ts[next_sample] - t) / h, x2 = x * x, x3 = x2 * x, x4 = x2 * x2;
            for (int m = 0; m < 7; m++) q[m] = P[m][0] * x + P[m][1] * x2 + P[m][2] * x3 + P[m][3] * x4;
            for (int j = 0; j < N; j++)
                positions[next_sample * N + j] =
                    y[j] + h * (q[0] * k1[j] + q[2] * k3[j] + q[3] * k4[j] + q[4] * k5[j] + q[5] * k6[j] + q[6] * k7[j]);
            next_sample++;
        }
        for (int i = 0; i < DIM; i++) {
            y[i] = y_new[i];
            k1[i] = k7[i];
        }
        t = t_new;
        for (int i = 0; i < DIM; i++)
            if (fabs(y[i]) > max_abs_state) DONE(STATE_BOUND);
        if (t >= t_end) DONE(SUCCESS);
        if (steps >= max_steps || (steps % PACE_CHECK == 0 && steps * span > max_steps * (t - t0))) DONE(MAX_STEPS);
        if (fabs(h) < min_step) DONE(STEP_COLLAPSE);
    }
#undef DONE
}

static void measure(const double *ts, const double *positions, long n_samples, int robust, long transient_start,
                    double amplitude_threshold, long window_start, double *omega, double *amplitude) {
    for (int j = 0; j < N; j++) {
        double low = INFINITY, high = -INFINITY;
        for (long k = window_start; k < n_samples; k++) {
            low = fmin(low, positions[k * N + j]);
            high = fmax(high, positions[k * N + j]);
        }
        amplitude[j] = 0.5 * (high - low);
        long start = robust ? transient_start : 0;
        double mean = 0.0;
        low = INFINITY;
        high = -INFINITY;
        for (long k = start; k < n_samples; k++) {
            mean += positions[k * N + j];
            low = fmin(low, positions[k * N + j]);
            high = fmax(high, positions[k * N + j]);
        }
        mean /= n_samples - start;
        if (robust && 0.5 * (high - low) < amplitude_threshold) {
            omega[j] = NAN;
            continue;
        }
        long count = 0;
        double first = 0.0, last = 0.0, previous = positions[start * N + j] - mean;
        for (long k = start + 1; k < n_samples; k++) {
            double current = positions[k * N + j] - mean;
            if ((previous > 0.0) != (current > 0.0)) {
                if (robust) {
                    double crossing = ts[k - 1] - previous * (ts[k] - ts[k - 1]) / (current - previous);
                    if (count == 0) first = crossing;
                    last = crossing;
                }
                count++;
            }
            previous = current;
        }
        if (!robust)
            omega[j] = M_PI * count / (ts[n_samples - 1] - ts[0]);
        else
            omega[j] = count >= 3 ? M_PI * (count - 1) / (last - first) : NAN;
    }
}

static int by_value(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* Integrates and measures law `law` `repeats` times and prints its line. */
static void run_law(const double *y0, const double *ts, long n_samples, double rtol, double atol, long max_steps,
                    double min_step, double max_abs_state, int robust, long transient_start,
                    double amplitude_threshold, long window_start, int repeats, double *positions, double *seconds) {
    int status = 0;
    long steps = 0, calls = 0;
    double omega[N], amplitude[N];
    for (int r = 0; r < repeats; r++) {
        struct timespec start, end;
        clock_gettime(CLOCK_MONOTONIC, &start);
        status = integrate(y0, ts, n_samples, rtol, atol, max_steps, min_step, max_abs_state, positions, &steps, &calls);
        if (status == SUCCESS)
            measure(ts, positions, n_samples, robust, transient_start, amplitude_threshold, window_start, omega, amplitude);
        else
            omega[0] = omega[1] = amplitude[0] = amplitude[1] = NAN;
        clock_gettime(CLOCK_MONOTONIC, &end);
        seconds[r] = (end.tv_sec - start.tv_sec) + 1e-9 * (end.tv_nsec - start.tv_nsec);
    }
    qsort(seconds, repeats, sizeof *seconds, by_value);
    printf("%d %ld %ld %.17g %.17g %.17g %.17g %.9g\n", status, steps, calls, omega[0], omega[1], amplitude[0],
           amplitude[1], seconds[repeats / 2]);
}

int main(void) {
    int repeats, robust, requested;
    double omega_ignored[2], y0[DIM], t0, t_end, rtol, atol, min_step, max_abs_state, amplitude_threshold;
    long n_samples, max_steps, transient_start, window_start;
    if (scanf("%d %d %lf %lf", &requested, &repeats, &omega_ignored[0], &omega_ignored[1]) != 4) return 2;
    for (int i = 0; i < N; i++)
        if (scanf("%lf", &alpha[i]) != 1) return 2;
    for (int i = 0; i < N; i++)
        if (scanf("%lf", &alpha_beta[i]) != 1) return 2;
    for (int i = 0; i < N; i++)
        if (scanf("%lf", &actuator[i]) != 1) return 2;
    for (int i = 0; i < N; i++)
        for (int j = 0; j < DIM; j++)
            if (scanf("%lf", &linear[i][j]) != 1) return 2;
    for (int i = 0; i < DIM; i++)
        if (scanf("%lf", &y0[i]) != 1) return 2;
    if (scanf("%lf %lf %ld %lf %lf %ld %lf %lf %d %ld %lf %ld", &t0, &t_end, &n_samples, &rtol, &atol, &max_steps,
              &min_step, &max_abs_state, &robust, &transient_start, &amplitude_threshold, &window_start) != 12)
        return 2;
    if (requested >= LAW_COUNT || repeats < 1 || n_samples < 2 || transient_start < 0 ||
        transient_start >= n_samples || window_start < 0 || window_start >= n_samples)
        return 2;
    double *ts = malloc(n_samples * sizeof *ts), *positions = malloc(n_samples * N * sizeof *positions);
    double *seconds = malloc(repeats * sizeof *seconds);
    if (!ts || !positions || !seconds) return 3;
    for (long k = 0; k < n_samples; k++) {  /* numpy.linspace; volatile: no fused k * step + t0 */
        volatile double offset = k * ((t_end - t0) / (n_samples - 1));
        ts[k] = k == n_samples - 1 ? t_end : t0 + offset;
    }
    int first = requested < 0 ? 0 : requested, last = requested < 0 ? LAW_COUNT - 1 : requested;
    for (law = first; law <= last; law++)
        run_law(y0, ts, n_samples, rtol, atol, max_steps, min_step, max_abs_state, robust, transient_start,
                amplitude_threshold, window_start, repeats, positions, seconds);
    return 0;
}
