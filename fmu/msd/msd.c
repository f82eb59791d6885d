/*
 * Mass-spring-damper as an FMI 2.0 co-simulation FMU, deliberately built
 * differently from cwh: structured variable names ("mass.s"), scattered value
 * references, a fixed-step RK4 integrator, and NO fmi2Get/SetFMUstate
 * (canGetAndSetFMUstate="false"). Its state is only reachable through the
 * fixed start-value parameters "mass.s_start"/"mass.v_start", i.e. by
 * re-initialisation. Used to exercise the "reinit" mode of FMUPropagator.
 *
 *   m s'' = f - k s - d s'
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_GUID "{0b7e4d1c-2a9f-4f3b-8c6d-5e1a9b2c0002}"

/* value references (not contiguous on purpose) */
#define VR_S 100
#define VR_V 101
#define VR_F 200
#define VR_MASS 300
#define VR_K 301
#define VR_D 302
#define VR_S0 400
#define VR_V0 401
#define VR_H 500

enum { INSTANTIATED, INIT, STEP, TERMINATED };

typedef struct {
    double s, v, f, mass, k, d, s0, v0, h, t;
    int mode;
    fmi2CallbackFunctions cb;
} Inst;

static void defaults(Inst *m) {
    m->s = m->v = m->f = 0.0;
    m->mass = 1.0; m->k = 1.0; m->d = 0.1;
    m->s0 = 1.0; m->v0 = 0.0; m->h = 1e-3; m->t = 0.0;
    m->mode = INSTANTIATED;
}

static double *ref(Inst *m, fmi2ValueReference r) {
    switch (r) {
    case VR_S: return &m->s;
    case VR_V: return &m->v;
    case VR_F: return &m->f;
    case VR_MASS: return &m->mass;
    case VR_K: return &m->k;
    case VR_D: return &m->d;
    case VR_S0: return &m->s0;
    case VR_V0: return &m->v0;
    case VR_H: return &m->h;
    default: return NULL;
    }
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)on; (void)n; (void)cat; return c ? fmi2OK : fmi2Error;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean vis, fmi2Boolean log) {
    (void)name; (void)res; (void)vis; (void)log;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, MODEL_GUID) != 0 || !cb) return NULL;
    Inst *m = (Inst *)calloc(1, sizeof(Inst));
    if (!m) return NULL;
    m->cb = *cb;
    defaults(m);
    return m;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real t0, fmi2Boolean d, fmi2Real e) {
    (void)a; (void)b; (void)d; (void)e;
    Inst *m = (Inst *)c;
    if (!m || m->mode != INSTANTIATED) return fmi2Error;
    m->t = t0;
    return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Inst *m = (Inst *)c;
    if (!m || m->mode != INSTANTIATED) return fmi2Error;
    m->mode = INIT;
    return fmi2OK;
}
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Inst *m = (Inst *)c;
    if (!m || m->mode != INIT) return fmi2Error;
    if (!(m->mass > 0.0) || !(m->h > 0.0)) return fmi2Error;
    m->s = m->s0; m->v = m->v0;
    m->mode = STEP;
    return fmi2OK;
}
fmi2Status fmi2Terminate(fmi2Component c) { if (!c) return fmi2Error; ((Inst *)c)->mode = TERMINATED; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { if (!c) return fmi2Error; defaults((Inst *)c); return fmi2OK; }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Inst *m = (Inst *)c;
    if (!m) return fmi2Error;
    for (size_t i = 0; i < n; i++) { double *p = ref(m, vr[i]); if (!p) return fmi2Error; v[i] = *p; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Inst *m = (Inst *)c;
    if (!m) return fmi2Error;
    for (size_t i = 0; i < n; i++) {
        fmi2ValueReference r = vr[i];
        if (r == VR_S || r == VR_V) return fmi2Error;                 /* outputs */
        if (m->mode == STEP && r != VR_F) return fmi2Error;           /* fixed parameters */
        double *dst = ref(m, r);
        if (!dst) return fmi2Error;
        *dst = v[i];
    }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) { (void)vr; (void)v; return (c && !n) ? fmi2OK : fmi2Error; }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) { (void)vr; (void)v; return (c && !n) ? fmi2OK : fmi2Error; }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) { (void)vr; (void)v; return (c && !n) ? fmi2OK : fmi2Error; }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) { (void)vr; (void)v; return (c && !n) ? fmi2OK : fmi2Error; }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) { (void)vr; (void)v; return (c && !n) ? fmi2OK : fmi2Error; }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) { (void)vr; (void)v; return (c && !n) ? fmi2OK : fmi2Error; }

/* no FMU state support */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) { (void)c; (void)s; (void)n; return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { (void)c; (void)s; (void)b; (void)n; return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) { (void)c; (void)b; (void)n; (void)s; return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference a[], size_t na, const fmi2ValueReference b[], size_t nb, const fmi2Real d[], fmi2Real e[]) {
    (void)c; (void)a; (void)na; (void)b; (void)nb; (void)d; (void)e; return fmi2Error;
}
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) {
    (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error;
}

static void deriv(const Inst *m, double s, double v, double *ds, double *dv) {
    *ds = v;
    *dv = (m->f - m->k * s - m->d * v) / m->mass;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real H, fmi2Boolean nsp) {
    (void)nsp;
    Inst *m = (Inst *)c;
    if (!m || m->mode != STEP || !(H >= 0.0)) return fmi2Error;
    if (!isfinite(m->f)) return fmi2Discard;
    int nsteps = (int)ceil(H / m->h - 1e-9);
    if (nsteps < 1) nsteps = 1;
    double h = H / nsteps;
    for (int i = 0; i < nsteps && H > 0.0; i++) {
        double s = m->s, v = m->v, k1s, k1v, k2s, k2v, k3s, k3v, k4s, k4v;
        deriv(m, s, v, &k1s, &k1v);
        deriv(m, s + 0.5 * h * k1s, v + 0.5 * h * k1v, &k2s, &k2v);
        deriv(m, s + 0.5 * h * k2s, v + 0.5 * h * k2v, &k3s, &k3v);
        deriv(m, s + h * k3s, v + h * k3v, &k4s, &k4v);
        m->s = s + h / 6.0 * (k1s + 2 * k2s + 2 * k3s + k4s);
        m->v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v);
    }
    m->t = t + H;
    return fmi2OK;
}
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) { (void)c; (void)s; (void)v; return fmi2Discard; }
