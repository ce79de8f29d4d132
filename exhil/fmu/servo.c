/* The valve-cylinder servo (servo_model.h) as an FMI 2.0 co-simulation FMU: the test plant of docs/fmu.md.
 * servo3.c is the same model as an FMI 3.0 FMU.
 *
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
#include "servo_model.h"

#define GUID "{8c4e810f-3df3-4a00-8276-176fa3c5c1f1}"

typedef struct {
    ServoModel m;
    int initialised;
    fmi2CallbackFunctions cb;
    fmi2String name;
} Servo;

static void say(Servo *s, fmi2Status status, const char *message) {
    if (s->cb.logger) s->cb.logger(s->cb.componentEnvironment, s->name, status, "logStatusError", message);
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
    servo_defaults(&s->m);
    return s;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stopDefined, fmi2Real stop) {
    (void)tolDefined; (void)tol; (void)stopDefined; (void)stop;
    ((Servo *)c)->m.time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Servo *s = c;
    if (s->m.i[FAIL_MODE] == 6) { say(s, fmi2Error, "servo: initialisation refused (fail_mode 6)"); return fmi2Error; }
    servo_initialise(&s->m);
    s->initialised = 1;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c) {
    Servo *s = c;
    servo_defaults(&s->m);
    s->initialised = 0;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) {
        int slot = servo_real_slot(vr[k], 0);
        if (slot < 0) return fmi2Error;
        value[k] = s->m.r[slot];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) {
        int slot = servo_real_slot(vr[k], 1);
        if (slot < 0) return fmi2Error;
        s->m.r[slot] = value[k];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) { if (vr[k] >= N_INT) return fmi2Error; value[k] = s->m.i[vr[k]]; }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    Servo *s = c;
    for (size_t k = 0; k < n; k++) { if (vr[k] >= N_INT) return fmi2Error; s->m.i[vr[k]] = value[k]; }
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
    int mode = servo_fault_due(&s->m, t, h);
    if (mode) {
        char text[120];
        snprintf(text, sizeof text, "servo: fail_mode %d at t = %.6f s", mode, t);
        switch (mode) {
        case 1: say(s, fmi2Error, text); return fmi2Error;
        case 2: say(s, fmi2Discard, text); return fmi2Discard;
        case 3: say(s, fmi2Fatal, text); return fmi2Fatal;
        case 4: case 5: case 7: servo_poison(&s->m, mode, t, h); return fmi2OK;
        default: break;
        }
    }
    servo_do_step(&s->m, t, h);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    if (k == fmi2LastSuccessfulTime) { *v = ((Servo *)c)->m.time; return fmi2OK; }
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
