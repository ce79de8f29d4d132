/* The valve-cylinder servo of docs/fmu.md: the model alone, shared by its two FMI wrappers
 * (servo.c for FMI 2.0, servo3.c for FMI 3.0), so that both run the same physics on the same doubles.
 *
 * Not the built-in excavator model: three independent cylinders, each behind a proportional valve
 * with a first-order spool lag, a first-order hydraulic velocity lag towards the valve's steady-state
 * flow (different extend and retract gains, slowed by the load through the pressure drop left across
 * the valve), and hard end stops. No linkage, no pressures, no pump: an FMU that gives positions,
 * velocities and spool positions only, so that the bench's other PlantState fields are NaN.
 *
 * Its own solver: explicit Euler at INTERNAL_STEP or finer inside each communication step.
 * The variables are one array of doubles indexed by the value references below (the same in both
 * modelDescriptions, exhil/fmu/servo.py), and one Integer, fail_mode (fault injection, tests).
 * With -DPOSITION_MM the positions (outputs and start parameters) are in mm.
 */
#ifndef SERVO_MODEL_H
#define SERVO_MODEL_H

#include <math.h>
#include <string.h>

#define INTERNAL_STEP 1e-4

#ifdef POSITION_MM
#define POS_SCALE 1000.0
#else
#define POS_SCALE 1.0
#endif

enum { U0 = 0, F0 = 3, Y0 = 6, V0 = 9, X0 = 12, KEXT0 = 15, KRET0 = 18, FSTALL0 = 21, TAU_VALVE = 24,
       TAU_CYL = 25, STROKE0 = 26, YSTART0 = 29, FAIL_TIME = 32, N_REAL = 33 };
enum { FAIL_MODE = 0, N_INT = 1 };

typedef struct {
    double r[N_REAL];
    int i[N_INT];
    double time;
} ServoModel;

static void servo_defaults(ServoModel *s) {
    static const double kext[3] = {0.16, 0.25, 0.24}, kret[3] = {0.14, 0.21, 0.20};
    static const double stall[3] = {75000.0, 50000.0, 45000.0}, stroke[3] = {0.59, 0.67, 0.62};
    memset(s->r, 0, sizeof s->r);
    memset(s->i, 0, sizeof s->i);
    for (int j = 0; j < 3; j++) {
        s->r[KEXT0 + j] = kext[j];
        s->r[KRET0 + j] = kret[j];
        s->r[FSTALL0 + j] = stall[j];
        s->r[STROKE0 + j] = stroke[j];
        s->r[YSTART0 + j] = 0.5 * stroke[j] * POS_SCALE;
    }
    s->r[TAU_VALVE] = 0.004;
    s->r[TAU_CYL] = 0.006;
    s->r[FAIL_TIME] = 1e30;
    s->time = 0.0;
}

/* at rest at the start positions, spools centred (the end of initialisation) */
static void servo_initialise(ServoModel *s) {
    for (int j = 0; j < 3; j++) {
        s->r[Y0 + j] = s->r[YSTART0 + j];
        s->r[V0 + j] = 0.0;
        s->r[X0 + j] = 0.0;
    }
}

static void servo_derivatives(const ServoModel *s, const double *r, double *dx, double *dv, double *dy) {
    for (int j = 0; j < 3; j++) {
        double u = r[U0 + j], x = r[X0 + j], v = r[V0 + j], y = r[Y0 + j] / POS_SCALE;
        if (u > 1.0) u = 1.0;
        if (u < -1.0) u = -1.0;
        dx[j] = (u - x) / s->r[TAU_VALVE];
        double gain = x >= 0.0 ? s->r[KEXT0 + j] : s->r[KRET0 + j];
        double drop = 1.0 - (x >= 0.0 ? 1.0 : -1.0) * r[F0 + j] / s->r[FSTALL0 + j];
        if (drop < 0.0) drop = 0.0;
        if (drop > 2.0) drop = 2.0;
        double vss = gain * x * sqrt(drop);
        dv[j] = (vss - v) / s->r[TAU_CYL];
        dy[j] = v;
        if ((y <= 0.0 && v < 0.0) || (y >= s->r[STROKE0 + j] && v > 0.0)) dy[j] = 0.0;
    }
}

/* one explicit Euler step of h */
static void servo_advance(ServoModel *s, double h) {
    double dx[3], dv[3], dy[3];
    servo_derivatives(s, s->r, dx, dv, dy);
    for (int j = 0; j < 3; j++) {
        double y = s->r[Y0 + j] / POS_SCALE + h * dy[j], v = s->r[V0 + j] + h * dv[j];
        double stroke = s->r[STROKE0 + j];
        if (y <= 0.0) { y = 0.0; if (v < 0.0) v = 0.0; }
        if (y >= stroke) { y = stroke; if (v > 0.0) v = 0.0; }
        s->r[X0 + j] += h * dx[j];
        s->r[V0 + j] = v;
        s->r[Y0 + j] = y * POS_SCALE;
    }
}

/* the number of internal steps a communication step of h takes */
static int servo_substeps(double h) {
    int n = (int)ceil(h / INTERNAL_STEP - 1e-9);
    return n < 1 ? 1 : n;
}

/* a communication step [t, t + h] with the inputs held */
static void servo_do_step(ServoModel *s, double t, double h) {
    int n = servo_substeps(h);
    for (int k = 0; k < n; k++) servo_advance(s, h / n);
    s->time = t + h;
}

/* the fault injection (tests) due in the step from t of h: its fail_mode, or 0 */
static int servo_fault_due(const ServoModel *s, double t, double h) {
    int mode = s->i[FAIL_MODE];
    return mode && t + 0.5 * h >= s->r[FAIL_TIME] ? mode : 0;
}

/* fault modes that change the outputs rather than the call's status (both wrappers) */
static void servo_poison(ServoModel *s, int mode, double t, double h) {
    if (mode == 4) for (int j = 0; j < 3; j++) s->r[Y0 + j] = NAN;          /* positions NaN */
    if (mode == 7) for (int j = 0; j < 3; j++) s->r[V0 + j] = INFINITY;     /* velocities infinite */
    if (mode == 5) { volatile double *nowhere = NULL; s->r[Y0] = *nowhere; } /* a segfault */
    s->time = t + h;
}

/* a value reference's Real (Float64) slot, or -1; outputs are not set */
static int servo_real_slot(unsigned vr, int for_set) {
    if (vr >= N_REAL) return -1;
    if (for_set && vr >= Y0 && vr < KEXT0) return -1;
    return (int)vr;
}

#endif
