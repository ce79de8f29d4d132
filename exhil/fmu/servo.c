/* A valve-cylinder servo as an FMI 2.0 co-simulation FMU: the test plant of docs/fmu.md.
 *
 * Not the built-in excavator model: three independent cylinders, each behind a proportional valve
 * with a first-order spool lag, a first-order hydraulic velocity lag towards the valve's steady-state
 * flow (different extend and retract gains, slowed by the load through the pressure drop left across
 * the valve), and hard end stops. No linkage, no pressures, no pump: an FMU that gives positions,
 * velocities and spool positions only, so that the bench's other PlantState fields are NaN.
 *
 * Its own solver: explicit Euler at INTERNAL_STEP or finer inside each communication step.
 * Fault injection (tests): the Integer parameter fail_mode, from fail_time on (s):
 *   1 fmi2DoStep returns fmi2Error, 2 fmi2Discard, 3 fmi2Fatal, 4 the positions become NaN,
 *   5 the library dereferences a null pointer (a segfault), 6 fmi2ExitInitializationMode fails,
 *   7 the velocities become infinite.
 * Compiled with -DFAIL_INSTANTIATE, fmi2Instantiate returns NULL; with -DPOSITION_MM, the positions
 * (outputs and start parameters) are in mm.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define GUID "{8c4e810f-3df3-4a00-8276-176fa3c5c1f1}"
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
    int initialised;
    fmi2CallbackFunctions cb;
    fmi2String name;
} Servo;

static void defaults(Servo *s) {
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

static void say(Servo *s, fmi2Status status, const char *message) {
    if (s->cb.logger) s->cb.logger(s->cb.componentEnvironment, s->name, status, "logStatusError", message);
}

static void derivatives(const Servo *s, const double *r, double *dx, double *dv, double *dy) {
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

static void advance(Servo *s, double h) {
    double dx[3], dv[3], dy[3];
    derivatives(s, s->r, dx, dv, dy);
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

/* ------------------------------------------------------------------ FMI 2.0 */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)c; (void)on; (void)n; (void)cat; return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)resources; (void)visible; (void)logging;
#ifdef FAIL_INSTANTIATE
    if (cb && cb->logger) cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                                     "servo: built to fail its instantiation (FAIL_INSTANTIATE)");
    return NULL;
#endif
    if (type != fmi2CoSimulation || !guid || strcmp(guid, GUID) != 0) return NULL;
    Servo *s = calloc(1, sizeof(Servo));
    if (!s) return NULL;
    if (cb) s->cb = *cb;
    s->name = name;
    defaults(s);
    return s;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stopDefined, fmi2Real stop) {
    (void)tolDefined; (void)tol; (void)stopDefined; (void)stop;
    ((Servo *)c)->time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Servo *s = c;
    if (s->i[FAIL_MODE] == 6) { say(s, fmi2Error, "servo: initialisation refused (fail_mode 6)"); return fmi2Error; }
    for (int j = 0; j < 3; j++) {        /* at rest at the start positions, spools centred */
        s->r[Y0 + j] = s->r[YSTART0 + j];
        s->r[V0 + j] = 0.0;
        s->r[X0 + j] = 0.0;
    }
    s->initialised = 1;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c) {
    Servo *s = c;
    defaults(s);
    s->initialised = 0;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= N_REAL) return fmi2Error;
        value[k] = s->r[vr[k]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= N_REAL || (vr[k] >= Y0 && vr[k] < KEXT0)) return fmi2Error;   /* outputs are not set */
        s->r[vr[k]] = value[k];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) { if (vr[k] >= N_INT) return fmi2Error; value[k] = s->i[vr[k]]; }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) { if (vr[k] >= N_INT) return fmi2Error; s->i[vr[k]] = value[k]; }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String value[]) {
    (void)c; (void)vr; (void)value; return n ? fmi2Error : fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Servo *s = c;
    (void)noSetPrior;
    int mode = s->i[FAIL_MODE];
    if (mode && t + 0.5 * h >= s->r[FAIL_TIME]) {
        char text[120];
        snprintf(text, sizeof text, "servo: fail_mode %d at t = %.6f s", mode, t);
        switch (mode) {
        case 1: say(s, fmi2Error, text); return fmi2Error;
        case 2: say(s, fmi2Discard, text); return fmi2Discard;
        case 3: say(s, fmi2Fatal, text); return fmi2Fatal;
        case 4: for (int j = 0; j < 3; j++) s->r[Y0 + j] = NAN; s->time = t + h; return fmi2OK;
        case 5: { volatile double *nowhere = NULL; s->r[Y0] = *nowhere; break; }
        case 7: for (int j = 0; j < 3; j++) s->r[V0 + j] = INFINITY; s->time = t + h; return fmi2OK;
        default: break;
        }
    }
    int n = (int)ceil(h / INTERNAL_STEP - 1e-9);
    if (n < 1) n = 1;
    for (int k = 0; k < n; k++) advance(s, h / n);
    s->time = t + h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    if (k == fmi2LastSuccessfulTime) { *v = ((Servo *)c)->time; return fmi2OK; }
    return fmi2Discard;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error;
}
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *st) { (void)c; (void)st; return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st) { (void)c; (void)st; return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *st) { (void)c; (void)st; return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t *n) { (void)c; (void)st; (void)n; return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte b[], size_t n) { (void)c; (void)st; (void)b; (void)n; return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *st) { (void)c; (void)b; (void)n; (void)st; return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) {
    (void)c; (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; return fmi2Error;
}
