/*
 * Acme LTI plant as an FMI 3.0 co-simulation FMU, in the style of the Modelica
 * Reference FMU "StateSpace": der(x) = A x + B u with x, u, A, B, x0 Float64
 * ARRAYS sized by the structural parameters n and m (UInt64, settable in
 * Configuration Mode only). RK4 in internal sub-steps of at most 0.01 s, so
 * any communication step is taken exactly. No FMU-state support: an importer
 * places the state by re-initialisation through x0.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"

#define TOKEN "{a0c3e000-0000-4000-8000-0000000005a3}"
#define MAXN 8
enum { VR_TIME = 0, VR_N = 1, VR_M = 2, VR_A = 3, VR_B = 4, VR_X0 = 5, VR_U = 6, VR_X = 7, VR_DX = 8 };
enum { INSTANTIATED, CONFIGURATION, INIT, STEP, TERMINATED };

typedef struct {
    fmi3UInt64 n, m;
    double A[MAXN * MAXN], B[MAXN * MAXN], x0[MAXN], u[MAXN], x[MAXN], time;
    int mode;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} SS;

static fmi3Status fail(fmi3Instance i, const char *msg) {
    SS *s = (SS *)i;
    if (s && s->log) s->log(s->env, fmi3Error, "logStatusError", msg);
    return fmi3Error;
}
static void unsupported_log(fmi3Instance i, const char *name) {
    char buf[160];
    snprintf(buf, sizeof buf, "%s is not supported", name);
    fail(i, buf);
}
#define UNSUPPORTED_LOG(i, name) unsupported_log(i, name)
#define HAVE_UINT64
#define HAVE_CONFIGURATION_MODE
#include "../common/fmi3_unsupported.h"

static void defaults(SS *s) {
    memset(s->A, 0, sizeof s->A); memset(s->B, 0, sizeof s->B);
    memset(s->x0, 0, sizeof s->x0); memset(s->u, 0, sizeof s->u); memset(s->x, 0, sizeof s->x);
    s->n = 2; s->m = 1; s->time = 0.0; s->mode = INSTANTIATED;
    /* the start values of modelDescription.xml: a lightly damped oscillator */
    s->A[0] = 0.0; s->A[1] = 1.0; s->A[2] = -1.0; s->A[3] = -0.1;
    s->B[0] = 0.0; s->B[1] = 1.0;
}

static size_t count(const SS *s, fmi3ValueReference vr) {
    switch (vr) {
    case VR_TIME: return 1;
    case VR_A: return (size_t)(s->n * s->n);
    case VR_B: return (size_t)(s->n * s->m);
    case VR_X0: case VR_X: case VR_DX: return (size_t)s->n;
    case VR_U: return (size_t)s->m;
    default: return 0;
    }
}

static void deriv(const SS *s, const double *x, double *dx) {
    for (size_t i = 0; i < s->n; i++) {
        double v = 0.0;
        for (size_t j = 0; j < s->n; j++) v += s->A[i * s->n + j] * x[j];   /* row-major */
        for (size_t j = 0; j < s->m; j++) v += s->B[i * s->m + j] * s->u[j];
        dx[i] = v;
    }
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed, fmi3Boolean early,
                                         const fmi3ValueReference req[], size_t nreq, fmi3InstanceEnvironment env,
                                         fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback upd) {
    if (!token || strcmp(token, TOKEN) != 0 || eventModeUsed) return NULL;
    SS *s = (SS *)calloc(1, sizeof(SS));
    if (!s) return NULL;
    s->env = env; s->log = log;
    defaults(s);
    return s;
}
void fmi3FreeInstance(fmi3Instance i) { free(i); }

fmi3Status fmi3EnterConfigurationMode(fmi3Instance i) {
    SS *s = (SS *)i;
    if (!s || s->mode != INSTANTIATED) return fail(i, "fmi3EnterConfigurationMode: not in Instantiated state");
    s->mode = CONFIGURATION;
    return fmi3OK;
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance i) {
    SS *s = (SS *)i;
    if (!s || s->mode != CONFIGURATION) return fail(i, "fmi3ExitConfigurationMode: not in Configuration Mode");
    s->mode = INSTANTIATED;
    return fmi3OK;
}

fmi3Status fmi3GetUInt64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3UInt64 v[], size_t nv) {
    SS *s = (SS *)i;
    if (!s || nv != n) return fmi3Error;
    for (size_t k = 0; k < n; k++) {
        if (vr[k] == VR_N) v[k] = s->n;
        else if (vr[k] == VR_M) v[k] = s->m;
        else return fail(i, "fmi3GetUInt64: unknown value reference");
    }
    return fmi3OK;
}
fmi3Status fmi3SetUInt64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3UInt64 v[], size_t nv) {
    SS *s = (SS *)i;
    if (!s || nv != n) return fmi3Error;
    if (s->mode != CONFIGURATION) return fail(i, "the structural parameters n and m can only be set in Configuration Mode");
    for (size_t k = 0; k < n; k++) {
        if (v[k] < 1 || v[k] > MAXN) return fail(i, "n and m must be between 1 and 8");
        if (vr[k] == VR_N) s->n = v[k];
        else if (vr[k] == VR_M) s->m = v[k];
        else return fail(i, "fmi3SetUInt64: unknown value reference");
    }
    return fmi3OK;
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance i, fmi3Boolean td, fmi3Float64 tol, fmi3Float64 t0, fmi3Boolean sd, fmi3Float64 ts) {
    SS *s = (SS *)i;
    if (!s || s->mode != INSTANTIATED) return fmi3Error;
    s->time = t0; s->mode = INIT;
    return fmi3OK;
}
fmi3Status fmi3ExitInitializationMode(fmi3Instance i) {
    SS *s = (SS *)i;
    if (!s || s->mode != INIT) return fmi3Error;
    memcpy(s->x, s->x0, sizeof s->x);
    s->mode = STEP;
    return fmi3OK;
}
fmi3Status fmi3Terminate(fmi3Instance i) { if (!i) return fmi3Error; ((SS *)i)->mode = TERMINATED; return fmi3OK; }
fmi3Status fmi3Reset(fmi3Instance i) { if (!i) return fmi3Error; defaults((SS *)i); return fmi3OK; }

fmi3Status fmi3GetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Float64 v[], size_t nv) {
    SS *s = (SS *)i;
    size_t at = 0;
    double dx[MAXN];
    if (!s) return fmi3Error;
    deriv(s, s->x, dx);
    for (size_t k = 0; k < n; k++) {
        size_t c = count(s, vr[k]);
        const double *src = vr[k] == VR_A ? s->A : vr[k] == VR_B ? s->B : vr[k] == VR_X0 ? s->x0 :
                            vr[k] == VR_U ? s->u : vr[k] == VR_X ? s->x : vr[k] == VR_DX ? dx : vr[k] == VR_TIME ? &s->time : NULL;
        if (!c || !src) return fail(i, "fmi3GetFloat64: unknown value reference");
        if (at + c > nv) return fail(i, "fmi3GetFloat64: nValues too small for the arrays asked for");
        memcpy(v + at, src, c * sizeof(double));
        at += c;
    }
    return at == nv ? fmi3OK : fail(i, "fmi3GetFloat64: nValues does not match the arrays asked for");
}
fmi3Status fmi3SetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Float64 v[], size_t nv) {
    SS *s = (SS *)i;
    size_t at = 0;
    if (!s) return fmi3Error;
    for (size_t k = 0; k < n; k++) {
        double *dst = vr[k] == VR_A ? s->A : vr[k] == VR_B ? s->B : vr[k] == VR_X0 ? s->x0 : vr[k] == VR_U ? s->u : NULL;
        size_t c = count(s, vr[k]);
        if (!dst) return fail(i, "fmi3SetFloat64: variable cannot be set");
        if (s->mode == STEP && vr[k] != VR_U) return fail(i, "fmi3SetFloat64: A, B and x0 are fixed after initialisation");
        if (at + c > nv) return fail(i, "fmi3SetFloat64: nValues too small for the arrays given");
        memcpy(dst, v + at, c * sizeof(double));
        at += c;
    }
    return at == nv ? fmi3OK : fail(i, "fmi3SetFloat64: nValues does not match the arrays given");
}

fmi3Status fmi3GetFMUState(fmi3Instance i, fmi3FMUState *st) { return fail(i, "no FMU state support"); }
fmi3Status fmi3SetFMUState(fmi3Instance i, fmi3FMUState st) { return fail(i, "no FMU state support"); }
fmi3Status fmi3FreeFMUState(fmi3Instance i, fmi3FMUState *st) { return fail(i, "no FMU state support"); }

fmi3Status fmi3DoStep(fmi3Instance i, fmi3Float64 t, fmi3Float64 h, fmi3Boolean nsp, fmi3Boolean *ev, fmi3Boolean *term,
                      fmi3Boolean *early, fmi3Float64 *last) {
    SS *s = (SS *)i;
    if (!s || s->mode != STEP) return fmi3Error;
    int k = (int)ceil(h / 0.01 - 1e-9);
    if (k < 1) k = 1;
    double dt = h / k, k1[MAXN], k2[MAXN], k3[MAXN], k4[MAXN], y[MAXN];
    size_t n = (size_t)s->n;
    for (int r = 0; r < k; r++) {
        deriv(s, s->x, k1);
        for (size_t j = 0; j < n; j++) y[j] = s->x[j] + 0.5 * dt * k1[j];
        deriv(s, y, k2);
        for (size_t j = 0; j < n; j++) y[j] = s->x[j] + 0.5 * dt * k2[j];
        deriv(s, y, k3);
        for (size_t j = 0; j < n; j++) y[j] = s->x[j] + dt * k3[j];
        deriv(s, y, k4);
        for (size_t j = 0; j < n; j++) s->x[j] += dt / 6.0 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]);
    }
    s->time = t + h;
    *ev = fmi3False; *term = fmi3False; *early = fmi3False; *last = t + h;
    return fmi3OK;
}
