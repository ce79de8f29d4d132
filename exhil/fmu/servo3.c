/* The valve-cylinder servo (servo_model.h) as an FMI 3.0 co-simulation FMU: the same model as servo.c's
 * FMI 2.0 FMU, on the same doubles (docs/fmu.md). Co-simulation only, no Event Mode (hasEventMode is
 * false): after fmi3ExitInitializationMode it is in Step Mode.
 *
 * Value references: the Float64 variables as in servo_model.h (0..32), fail_mode (Int32) 33, time
 * (the independent variable) 34; FMI 3.0 wants them unique across types.
 *
 * Fault injection (tests): the Int32 parameter fail_mode, from fail_time on (s):
 *   1 fmi3DoStep returns fmi3Error, 2 fmi3Discard, 3 fmi3Fatal, 4 the positions become NaN,
 *   5 the library dereferences a null pointer (a segfault), 6 fmi3ExitInitializationMode fails,
 *   7 the velocities become infinite,
 *   8 each fmi3DoStep returns early after its first internal step (earlyReturn, lastSuccessfulTime),
 *     whether or not the importer allowed it: a conforming FMU would look at earlyReturnAllowed, this
 *     one does not, so that the importer's own check is tested too,
 *   9 fmi3DoStep asks to stop the simulation (terminateSimulation),
 *   10 fmi3DoStep says eventHandlingNeeded, which the standard forbids without Event Mode.
 * Compiled with -DFAIL_INSTANTIATE, fmi3InstantiateCoSimulation returns NULL; with -DPOSITION_MM, the
 * positions (outputs and start parameters) are in mm.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "servo_model.h"

#define TOKEN "{5e0c7b8a-2f7d-4c4b-9b0e-3a1f6c2d9e41}"
#define VR_FAIL_MODE 33
#define VR_TIME 34

typedef struct {
    ServoModel m;
    int logging;
    int early_return_allowed;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} Servo3;

static const char *CATEGORY[] = {"logStatusOK", "logStatusWarning", "logStatusDiscard", "logStatusError",
                                 "logStatusFatal"};

static void say(Servo3 *s, fmi3Status status, const char *message) {
    if (s->logging && s->log) s->log(s->env, status, CATEGORY[status], message);
}

/* ------------------------------------------------------------------ common functions */
const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean on, size_t n, const fmi3String cat[]) {
    (void)n; (void)cat;               /* it logs the status categories only */
    ((Servo3 *)c)->logging = on;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String name, fmi3String token, fmi3String resources,
                                          fmi3Boolean visible, fmi3Boolean logging,
                                          fmi3InstanceEnvironment env, fmi3LogMessageCallback log) {
    (void)name; (void)resources; (void)visible;
    if (logging && log) log(env, fmi3Error, "logStatusError", "servo: a co-simulation FMU only");
    (void)token;
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token, fmi3String resources,
                                         fmi3Boolean visible, fmi3Boolean logging, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed, const fmi3ValueReference required[],
                                         size_t nRequired, fmi3InstanceEnvironment env,
                                         fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback update) {
    (void)name; (void)resources; (void)visible; (void)required; (void)update;
#ifdef FAIL_INSTANTIATE
    if (logging && log) log(env, fmi3Error, "logStatusError", "servo: built to fail its instantiation (FAIL_INSTANTIATE)");
    return NULL;
#endif
    if (!token || strcmp(token, TOKEN) != 0) {
        if (logging && log) log(env, fmi3Error, "logStatusError", "servo: wrong instantiationToken");
        return NULL;
    }
    if (eventModeUsed || nRequired) {
        if (logging && log) log(env, fmi3Error, "logStatusError", "servo: no Event Mode, no intermediate variables");
        return NULL;
    }
    Servo3 *s = calloc(1, sizeof(Servo3));
    if (!s) return NULL;
    s->logging = logging;
    s->early_return_allowed = earlyReturnAllowed;
    s->env = env;
    s->log = log;
    servo_defaults(&s->m);
    return s;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String name, fmi3String token, fmi3String resources,
                                               fmi3Boolean visible, fmi3Boolean logging,
                                               fmi3InstanceEnvironment env, fmi3LogMessageCallback log,
                                               fmi3ClockUpdateCallback clock, fmi3LockPreemptionCallback lock,
                                               fmi3UnlockPreemptionCallback unlock) {
    (void)name; (void)token; (void)resources; (void)visible; (void)clock; (void)lock; (void)unlock;
    if (logging && log) log(env, fmi3Error, "logStatusError", "servo: a co-simulation FMU only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance c) { free(c); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean tolDefined, fmi3Float64 tol, fmi3Float64 start,
                                       fmi3Boolean stopDefined, fmi3Float64 stop) {
    (void)tolDefined; (void)tol; (void)stopDefined; (void)stop;
    ((Servo3 *)c)->m.time = start;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    Servo3 *s = c;
    if (s->m.i[FAIL_MODE] == 6) { say(s, fmi3Error, "servo: initialisation refused (fail_mode 6)"); return fmi3Error; }
    servo_initialise(&s->m);
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance c) {
    say(c, fmi3Error, "servo: no Event Mode (hasEventMode is false)");
    return fmi3Error;
}

fmi3Status fmi3Terminate(fmi3Instance c) { (void)c; return fmi3OK; }

fmi3Status fmi3Reset(fmi3Instance c) {
    servo_defaults(&((Servo3 *)c)->m);
    return fmi3OK;
}

/* ------------------------------------------------------------------ getting and setting values */
fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 v[], size_t nv) {
    Servo3 *s = c;
    if (nv != nvr) return fmi3Error;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] == VR_TIME) { v[k] = s->m.time; continue; }
        int slot = servo_real_slot(vr[k], 0);
        if (slot < 0) return fmi3Error;
        v[k] = s->m.r[slot];
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 v[], size_t nv) {
    Servo3 *s = c;
    if (nv != nvr) return fmi3Error;
    for (size_t k = 0; k < nvr; k++) {
        int slot = servo_real_slot(vr[k], 1);
        if (slot < 0) return fmi3Error;
        s->m.r[slot] = v[k];
    }
    return fmi3OK;
}

fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Int32 v[], size_t nv) {
    Servo3 *s = c;
    if (nv != nvr) return fmi3Error;
    for (size_t k = 0; k < nvr; k++) { if (vr[k] != VR_FAIL_MODE) return fmi3Error; v[k] = s->m.i[FAIL_MODE]; }
    return fmi3OK;
}

fmi3Status fmi3SetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 v[], size_t nv) {
    Servo3 *s = c;
    if (nv != nvr) return fmi3Error;
    for (size_t k = 0; k < nvr; k++) { if (vr[k] != VR_FAIL_MODE) return fmi3Error; s->m.i[FAIL_MODE] = v[k]; }
    return fmi3OK;
}

/* the types it has no variable of: any value reference is an error */
#define NO_VARIABLES(get, set, T)                                                                          \
    fmi3Status get(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, T v[], size_t nv) {         \
        (void)c; (void)vr; (void)v; (void)nv; return nvr ? fmi3Error : fmi3OK;                            \
    }                                                                                                      \
    fmi3Status set(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const T v[], size_t nv) {   \
        (void)c; (void)vr; (void)v; (void)nv; return nvr ? fmi3Error : fmi3OK;                            \
    }
NO_VARIABLES(fmi3GetFloat32, fmi3SetFloat32, fmi3Float32)
NO_VARIABLES(fmi3GetInt8, fmi3SetInt8, fmi3Int8)
NO_VARIABLES(fmi3GetUInt8, fmi3SetUInt8, fmi3UInt8)
NO_VARIABLES(fmi3GetInt16, fmi3SetInt16, fmi3Int16)
NO_VARIABLES(fmi3GetUInt16, fmi3SetUInt16, fmi3UInt16)
NO_VARIABLES(fmi3GetUInt32, fmi3SetUInt32, fmi3UInt32)
NO_VARIABLES(fmi3GetInt64, fmi3SetInt64, fmi3Int64)
NO_VARIABLES(fmi3GetUInt64, fmi3SetUInt64, fmi3UInt64)
NO_VARIABLES(fmi3GetBoolean, fmi3SetBoolean, fmi3Boolean)
NO_VARIABLES(fmi3GetString, fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, size_t sizes[], fmi3Binary v[],
                         size_t nv) {
    (void)c; (void)vr; (void)sizes; (void)v; (void)nv; return nvr ? fmi3Error : fmi3OK;
}
fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const size_t sizes[],
                         const fmi3Binary v[], size_t nv) {
    (void)c; (void)vr; (void)sizes; (void)v; (void)nv; return nvr ? fmi3Error : fmi3OK;
}
fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Clock v[]) {
    (void)c; (void)vr; (void)v; return nvr ? fmi3Error : fmi3OK;
}
fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock v[]) {
    (void)c; (void)vr; (void)v; return nvr ? fmi3Error : fmi3OK;
}

/* ------------------------------------------------------------------ co-simulation */
fmi3Status fmi3EnterStepMode(fmi3Instance c) { (void)c; return fmi3OK; }

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 t, fmi3Float64 h, fmi3Boolean noSetPrior,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn,
                      fmi3Float64 *lastSuccessfulTime) {
    Servo3 *s = c;
    (void)noSetPrior;
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = t;
    int mode = servo_fault_due(&s->m, t, h);
    if (mode) {
        char text[120];
        snprintf(text, sizeof text, "servo: fail_mode %d at t = %.6f s", mode, t);
        switch (mode) {
        case 1: say(s, fmi3Error, text); return fmi3Error;
        case 2: say(s, fmi3Discard, text); return fmi3Discard;
        case 3: say(s, fmi3Fatal, text); return fmi3Fatal;
        case 4: case 5: case 7: servo_poison(&s->m, mode, t, h); *lastSuccessfulTime = t + h; return fmi3OK;
        case 8: {
            int n = servo_substeps(h);
            if (n > 1) {             /* one internal step, then back to the importer */
                servo_advance(&s->m, h / n);
                s->m.time = t + h / n;
                *earlyReturn = fmi3True;
                *lastSuccessfulTime = s->m.time;
                return fmi3OK;
            }
            break;
        }
        case 9: say(s, fmi3Warning, text); *terminateSimulation = fmi3True; break;
        case 10: *eventHandlingNeeded = fmi3True; break;
        default: break;
        }
    }
    servo_do_step(&s->m, t, h);
    *lastSuccessfulTime = s->m.time;
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 o[],
                                    fmi3Float64 v[], size_t nv) {
    (void)c; (void)vr; (void)nvr; (void)o; (void)v; (void)nv; return fmi3Error;
}

/* ------------------------------------------------------------------ what it does not provide */
#define UNSUPPORTED(c) do { say((Servo3 *)(c), fmi3Error, "servo: not supported"); return fmi3Error; } while (0)

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference vr, size_t *n) {
    (void)vr; (void)n; UNSUPPORTED(c);
}
fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dep, size_t ed[], fmi3ValueReference ind[],
                                       size_t ei[], fmi3DependencyKind kinds[], size_t n) {
    (void)dep; (void)ed; (void)ind; (void)ei; (void)kinds; (void)n; UNSUPPORTED(c);
}
fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *st) { (void)st; UNSUPPORTED(c); }
fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState st) { (void)st; UNSUPPORTED(c); }
fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *st) { (void)st; UNSUPPORTED(c); }
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState st, size_t *n) { (void)st; (void)n; UNSUPPORTED(c); }
fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState st, fmi3Byte b[], size_t n) {
    (void)st; (void)b; (void)n; UNSUPPORTED(c);
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte b[], size_t n, fmi3FMUState *st) {
    (void)b; (void)n; (void)st; UNSUPPORTED(c);
}
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance c, const fmi3ValueReference u[], size_t nu,
                                        const fmi3ValueReference k[], size_t nk, const fmi3Float64 seed[], size_t ns,
                                        fmi3Float64 sens[], size_t nsens) {
    (void)u; (void)nu; (void)k; (void)nk; (void)seed; (void)ns; (void)sens; (void)nsens; UNSUPPORTED(c);
}
fmi3Status fmi3GetAdjointDerivative(fmi3Instance c, const fmi3ValueReference u[], size_t nu,
                                    const fmi3ValueReference k[], size_t nk, const fmi3Float64 seed[], size_t ns,
                                    fmi3Float64 sens[], size_t nsens) {
    (void)u; (void)nu; (void)k; (void)nk; (void)seed; (void)ns; (void)sens; (void)nsens; UNSUPPORTED(c);
}
fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) { UNSUPPORTED(c); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) { UNSUPPORTED(c); }
fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t n, fmi3Float64 iv[],
                                  fmi3IntervalQualifier q[]) {
    (void)vr; (void)n; (void)iv; (void)q; UNSUPPORTED(c);
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t n, fmi3UInt64 cnt[],
                                   fmi3UInt64 res[], fmi3IntervalQualifier q[]) {
    (void)vr; (void)n; (void)cnt; (void)res; (void)q; UNSUPPORTED(c);
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t n, fmi3Float64 sh[]) {
    (void)vr; (void)n; (void)sh; UNSUPPORTED(c);
}
fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t n, fmi3UInt64 cnt[],
                                fmi3UInt64 res[]) {
    (void)vr; (void)n; (void)cnt; (void)res; UNSUPPORTED(c);
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t n, const fmi3Float64 iv[]) {
    (void)vr; (void)n; (void)iv; UNSUPPORTED(c);
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t n, const fmi3UInt64 cnt[],
                                   const fmi3UInt64 res[]) {
    (void)vr; (void)n; (void)cnt; (void)res; UNSUPPORTED(c);
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t n, const fmi3Float64 sh[]) {
    (void)vr; (void)n; (void)sh; UNSUPPORTED(c);
}
fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t n, const fmi3UInt64 cnt[],
                                const fmi3UInt64 res[]) {
    (void)vr; (void)n; (void)cnt; (void)res; UNSUPPORTED(c);
}
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) { UNSUPPORTED(c); }
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *need, fmi3Boolean *term, fmi3Boolean *nom,
                                    fmi3Boolean *val, fmi3Boolean *next, fmi3Float64 *t) {
    (void)need; (void)term; (void)nom; (void)val; (void)next; (void)t; UNSUPPORTED(c);
}
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) { UNSUPPORTED(c); }
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean noSet, fmi3Boolean *event, fmi3Boolean *term) {
    (void)noSet; (void)event; (void)term; UNSUPPORTED(c);
}
fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 t) { (void)t; UNSUPPORTED(c); }
fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t n) { (void)x; (void)n; UNSUPPORTED(c); }
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 dx[], size_t n) {
    (void)dx; (void)n; UNSUPPORTED(c);
}
fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 z[], size_t n) { (void)z; (void)n; UNSUPPORTED(c); }
fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) { (void)x; (void)n; UNSUPPORTED(c); }
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    (void)x; (void)n; UNSUPPORTED(c);
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *n) { (void)n; UNSUPPORTED(c); }
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *n) { (void)n; UNSUPPORTED(c); }
fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clock, fmi3Float64 t) {
    (void)clock; (void)t; UNSUPPORTED(c);
}
