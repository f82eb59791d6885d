/*
 * Clohessy-Wiltshire (Hill) relative-motion plant of one deputy as an
 * FMI 2.0 co-simulation FMU.
 *
 *   state  [x, y, z, vx, vy, vz]  (m, m/s), Hill frame
 *   input  [Fx, Fy, Fz]           (N), held constant over a step (ZOH)
 *
 *   xdd =  3 n^2 x + 2 n yd + Fx/m
 *   ydd = -2 n xd           + Fy/m
 *   zdd = -n^2 z            + Fz/m
 *
 * doStep uses the exact zero-order-hold discretisation of this LTI model:
 * exp([[A, B], [0, 0]] h) = [[Phi, Gamma], [0, I]], computed by scaling and
 * squaring with a Taylor series (accurate to ~1e-15 relative), cached per
 * (h, m, n).
 *
 * The parameters x0..vz0 are the initial state and are *tunable*: writing
 * one of them in Step Mode also overwrites the corresponding live state
 * component (a re-seed). This is how a master puts the plant at an arbitrary
 * state without re-initialising it.
 *
 * The FMU state (fmi2GetFMUstate / fmi2SetFMUstate / serialisation) holds the
 * full numeric instance data: state, inputs, parameters, start values, time.
 *
 * Written against the FMI 2.0 headers only (no SDK).
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_GUID "{6f1c3a52-5d0e-4b8e-9a51-c3a2e7d10001}"
#define STATE_MAGIC 0x43574831u /* "CWH1" */

enum {
    VR_X = 0, VR_Y, VR_Z, VR_VX, VR_VY, VR_VZ, /* 0..5 outputs  */
    VR_FX, VR_FY, VR_FZ,                      /* 6..8 inputs   */
    VR_M, VR_N,                               /* 9..10 params  */
    VR_X0, VR_Y0, VR_Z0, VR_VX0, VR_VY0, VR_VZ0, /* 11..16 start */
    VR_TIME,                                  /* 17: independent time */
    N_VR
};

typedef enum { M_INSTANTIATED, M_INIT, M_STEP, M_TERMINATED, M_ERROR } Mode;

/* Everything that makes up the FMU state (plain data, serialised verbatim). */
typedef struct {
    double x[6];
    double u[3];
    double m, n;
    double x0[6];
    double time;
    int mode;
} Data;

typedef struct {
    Data d;
    /* cached discretisation */
    int cache_valid;
    double cache_h, cache_m, cache_n;
    double Phi[36], Gam[18];
    /* environment */
    fmi2CallbackFunctions cb;
    char *name;
    int logging;
} Model;

static void logmsg(Model *mdl, fmi2Status st, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (!mdl || !mdl->cb.logger) return;
    if (st == fmi2OK && !mdl->logging) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    mdl->cb.logger(mdl->cb.componentEnvironment, mdl->name, st, st >= fmi2Error ? "logStatusError" : "logEvents", "%s", buf);
}

static void set_defaults(Data *d) {
    memset(d, 0, sizeof *d);
    d->m = 12.0;
    d->n = 0.001027;
    d->mode = M_INSTANTIATED;
}

/* ---------------------------------------------------------------- expm --- */
#define NA 9
static void matmul9(const double *a, const double *b, double *c) {
    double t[NA * NA];
    for (int i = 0; i < NA; i++)
        for (int j = 0; j < NA; j++) {
            double s = 0.0;
            for (int k = 0; k < NA; k++) s += a[i * NA + k] * b[k * NA + j];
            t[i * NA + j] = s;
        }
    memcpy(c, t, sizeof t);
}

static void expm9(const double *M, double *E) {
    double norm = 0.0;
    for (int j = 0; j < NA; j++) {
        double s = 0.0;
        for (int i = 0; i < NA; i++) s += fabs(M[i * NA + j]);
        if (s > norm) norm = s;
    }
    int sq = 0;
    while (norm > 0.125 && sq < 60) { norm *= 0.5; sq++; }
    double scale = ldexp(1.0, -sq);
    double X[NA * NA], term[NA * NA];
    for (int i = 0; i < NA * NA; i++) X[i] = M[i] * scale;
    memset(E, 0, sizeof(double) * NA * NA);
    memset(term, 0, sizeof term);
    for (int i = 0; i < NA; i++) { E[i * NA + i] = 1.0; term[i * NA + i] = 1.0; }
    for (int k = 1; k <= 30; k++) {
        matmul9(term, X, term);
        double tmax = 0.0;
        for (int i = 0; i < NA * NA; i++) { term[i] /= (double)k; E[i] += term[i]; if (fabs(term[i]) > tmax) tmax = fabs(term[i]); }
        if (tmax < 1e-18) break;
    }
    for (int s = 0; s < sq; s++) matmul9(E, E, E);
}

static void update_cache(Model *mdl, double h) {
    Data *d = &mdl->d;
    if (mdl->cache_valid && mdl->cache_h == h && mdl->cache_m == d->m && mdl->cache_n == d->n) return;
    double M[NA * NA], E[NA * NA];
    double n = d->n;
    memset(M, 0, sizeof M);
    /* A */
    M[0 * NA + 3] = 1.0; M[1 * NA + 4] = 1.0; M[2 * NA + 5] = 1.0;
    M[3 * NA + 0] = 3.0 * n * n; M[3 * NA + 4] = 2.0 * n;
    M[4 * NA + 3] = -2.0 * n;
    M[5 * NA + 2] = -n * n;
    /* B */
    M[3 * NA + 6] = 1.0 / d->m; M[4 * NA + 7] = 1.0 / d->m; M[5 * NA + 8] = 1.0 / d->m;
    for (int i = 0; i < NA * NA; i++) M[i] *= h;
    expm9(M, E);
    for (int i = 0; i < 6; i++) {
        for (int j = 0; j < 6; j++) mdl->Phi[i * 6 + j] = E[i * NA + j];
        for (int j = 0; j < 3; j++) mdl->Gam[i * 3 + j] = E[i * NA + 6 + j];
    }
    mdl->cache_h = h; mdl->cache_m = d->m; mdl->cache_n = d->n; mdl->cache_valid = 1;
}

/* ------------------------------------------------------ FMI 2.0 common --- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String cat[]) {
    (void)n; (void)cat;
    if (!c) return fmi2Error;
    ((Model *)c)->logging = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String resourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)resourceLocation; (void)visible;
    if (!functions) return NULL;
    Model tmp;
    memset(&tmp, 0, sizeof tmp);
    tmp.cb = *functions;
    tmp.name = (char *)(instanceName ? instanceName : "cwh");
    if (fmuType != fmi2CoSimulation) { logmsg(&tmp, fmi2Error, "cwh supports co-simulation only"); return NULL; }
    if (!fmuGUID || strcmp(fmuGUID, MODEL_GUID) != 0) { logmsg(&tmp, fmi2Error, "GUID mismatch: %s", fmuGUID ? fmuGUID : "(null)"); return NULL; }
    Model *mdl = (Model *)calloc(1, sizeof(Model));
    if (!mdl) return NULL;
    mdl->cb = *functions;
    const char *nm = instanceName ? instanceName : "cwh";
    mdl->name = (char *)malloc(strlen(nm) + 1);
    if (mdl->name) strcpy(mdl->name, nm);
    mdl->logging = loggingOn;
    set_defaults(&mdl->d);
    return mdl;
}

void fmi2FreeInstance(fmi2Component c) {
    Model *mdl = (Model *)c;
    if (!mdl) return;
    free(mdl->name);
    free(mdl);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real startTime,
                               fmi2Boolean stopDef, fmi2Real stopTime) {
    (void)tolDef; (void)tol; (void)stopDef; (void)stopTime;
    Model *mdl = (Model *)c;
    if (!mdl || mdl->d.mode != M_INSTANTIATED) return fmi2Error;
    mdl->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Model *mdl = (Model *)c;
    if (!mdl || mdl->d.mode != M_INSTANTIATED) return fmi2Error;
    mdl->d.mode = M_INIT;
    memcpy(mdl->d.x, mdl->d.x0, sizeof mdl->d.x);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Model *mdl = (Model *)c;
    if (!mdl || mdl->d.mode != M_INIT) return fmi2Error;
    memcpy(mdl->d.x, mdl->d.x0, sizeof mdl->d.x);
    mdl->d.mode = M_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Model *mdl = (Model *)c;
    if (!mdl) return fmi2Error;
    mdl->d.mode = M_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Model *mdl = (Model *)c;
    if (!mdl) return fmi2Error;
    set_defaults(&mdl->d);
    mdl->cache_valid = 0;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Model *mdl = (Model *)c;
    if (!mdl) return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    const Data *d = &mdl->d;
    for (size_t i = 0; i < nvr; i++) {
        fmi2ValueReference r = vr[i];
        if (r <= VR_VZ) value[i] = d->x[r];
        else if (r <= VR_FZ) value[i] = d->u[r - VR_FX];
        else if (r == VR_M) value[i] = d->m;
        else if (r == VR_N) value[i] = d->n;
        else if (r <= VR_VZ0) value[i] = d->x0[r - VR_X0];
        else if (r == VR_TIME) value[i] = d->time;
        else { logmsg(mdl, fmi2Error, "fmi2GetReal: unknown value reference %u", r); return fmi2Error; }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Model *mdl = (Model *)c;
    if (!mdl) return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    Data *d = &mdl->d;
    if (d->mode == M_TERMINATED || d->mode == M_ERROR) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        fmi2ValueReference r = vr[i];
        double v = value[i];
        if (r >= VR_FX && r <= VR_FZ) d->u[r - VR_FX] = v;
        else if (r == VR_M) {
            if (!(v > 0.0) || !isfinite(v)) { logmsg(mdl, fmi2Error, "m must be positive and finite, got %g", v); return fmi2Error; }
            d->m = v;
        } else if (r == VR_N) {
            if (!isfinite(v)) { logmsg(mdl, fmi2Error, "n must be finite"); return fmi2Error; }
            d->n = v;
        } else if (r >= VR_X0 && r <= VR_VZ0) {
            d->x0[r - VR_X0] = v;
            if (d->mode == M_STEP || d->mode == M_INIT) d->x[r - VR_X0] = v; /* re-seed */
        } else {
            logmsg(mdl, fmi2Error, "fmi2SetReal: value reference %u is not settable", r);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)vr; (void)value; return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)vr; (void)value; return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value; return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)vr; (void)value; return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr; (void)value; return (c && nvr == 0) ? fmi2OK : fmi2Error;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value; return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

/* FMU state ------------------------------------------------------------- */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state) {
    Model *mdl = (Model *)c;
    if (!mdl || !state) return fmi2Error;
    Data *s = (Data *)(*state);
    if (!s) { s = (Data *)malloc(sizeof(Data)); if (!s) return fmi2Error; }
    *s = mdl->d;
    *state = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state) {
    Model *mdl = (Model *)c;
    if (!mdl || !state) return fmi2Error;
    mdl->d = *(const Data *)state;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state) {
    (void)c;
    if (!state) return fmi2Error;
    free(*state);
    *state = NULL;
    return fmi2OK;
}

#define SER_SIZE (2 * sizeof(unsigned int) + sizeof(Data))

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size) {
    if (!c || !state || !size) return fmi2Error;
    *size = SER_SIZE;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte buf[], size_t size) {
    if (!c || !state || !buf || size < SER_SIZE) return fmi2Error;
    unsigned int hdr[2] = {STATE_MAGIC, (unsigned int)sizeof(Data)};
    memcpy(buf, hdr, sizeof hdr);
    memcpy(buf + sizeof hdr, state, sizeof(Data));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte buf[], size_t size, fmi2FMUstate *state) {
    Model *mdl = (Model *)c;
    if (!mdl || !buf || !state) return fmi2Error;
    unsigned int hdr[2];
    if (size != SER_SIZE) { logmsg(mdl, fmi2Error, "serialized state has %zu bytes, expected %zu", size, (size_t)SER_SIZE); return fmi2Error; }
    memcpy(hdr, buf, sizeof hdr);
    if (hdr[0] != STATE_MAGIC || hdr[1] != sizeof(Data)) { logmsg(mdl, fmi2Error, "not a cwh FMU state"); return fmi2Error; }
    Data *s = (Data *)(*state);
    if (!s) { s = (Data *)malloc(sizeof(Data)); if (!s) return fmi2Error; }
    memcpy(s, buf + sizeof hdr, sizeof(Data));
    *state = s;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference k[], size_t nk, const fmi2Real dk[], fmi2Real du[]) {
    (void)c; (void)u; (void)nu; (void)k; (void)nk; (void)dk; (void)du;
    return fmi2Error;
}

/* ------------------------------------------------------ Model Exchange --- */
fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *e) { (void)c; (void)e; return fmi2Error; }
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean a, fmi2Boolean *b, fmi2Boolean *t) {
    (void)c; (void)a; (void)b; (void)t; return fmi2Error;
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { (void)c; (void)t; return fmi2Error; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) { (void)c; (void)x; (void)n; return fmi2Error; }
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n) { (void)c; (void)dx; (void)n; return fmi2Error; }
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) { (void)c; (void)z; (void)n; return fmi2Error; }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) { (void)c; (void)x; (void)n; return fmi2Error; }
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) { (void)c; (void)x; (void)n; return fmi2Error; }

/* ------------------------------------------------------- Co-Simulation --- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)c; (void)vr; (void)nvr; (void)order; (void)value; return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)c; (void)vr; (void)nvr; (void)order; (void)value; return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    (void)noSetPrior;
    Model *mdl = (Model *)c;
    if (!mdl) return fmi2Error;
    Data *d = &mdl->d;
    if (d->mode != M_STEP) { logmsg(mdl, fmi2Error, "fmi2DoStep called outside Step Mode"); return fmi2Error; }
    if (!(h >= 0.0) || !isfinite(h)) { logmsg(mdl, fmi2Error, "invalid step size %g", h); return fmi2Error; }
    for (int i = 0; i < 3; i++)
        if (!isfinite(d->u[i])) { logmsg(mdl, fmi2Discard, "non-finite input F[%d]; step discarded", i); return fmi2Discard; }
    if (fabs(t - d->time) > 1e-9 * (1.0 + fabs(t)))
        logmsg(mdl, fmi2OK, "communication point %g differs from internal time %g", t, d->time);
    if (h > 0.0) {
        update_cache(mdl, h);
        double xn[6];
        for (int i = 0; i < 6; i++) {
            double s = 0.0;
            for (int j = 0; j < 6; j++) s += mdl->Phi[i * 6 + j] * d->x[j];
            for (int j = 0; j < 3; j++) s += mdl->Gam[i * 3 + j] * d->u[j];
            xn[i] = s;
        }
        for (int i = 0; i < 6; i++)
            if (!isfinite(xn[i])) { logmsg(mdl, fmi2Discard, "state became non-finite; step discarded"); return fmi2Discard; }
        memcpy(d->x, xn, sizeof xn);
    }
    d->time = t + h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v) {
    Model *mdl = (Model *)c;
    if (mdl && s == fmi2LastSuccessfulTime && v) { *v = mdl->d.time; return fmi2OK; }
    return fmi2Discard;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v) {
    if (c && s == fmi2Terminated && v) { *v = fmi2False; return fmi2OK; }
    return fmi2Discard;
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
