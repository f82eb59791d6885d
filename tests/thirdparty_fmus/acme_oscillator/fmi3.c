/* Acme oscillator, FMI 3.0 co-simulation glue (no event mode). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"
#include "oscillator.h"

#define TOKEN "{a0c3e000-0000-4000-8000-0000000000a3}"

typedef struct { Osc o; fmi3InstanceEnvironment env; fmi3LogMessageCallback log; } Inst;

static fmi3Status fail(fmi3Instance i, const char *msg) {
    Inst *m = (Inst *)i;
    if (m && m->log) m->log(m->env, fmi3Error, "logStatusError", msg);
    return fmi3Error;
}
static void unsupported_log(fmi3Instance i, const char *name) {
    char buf[160];
    snprintf(buf, sizeof buf, "%s is not supported", name);
    fail(i, buf);
}
#define UNSUPPORTED_LOG(i, name) unsupported_log(i, name)
#include "../common/fmi3_unsupported.h"

fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed, fmi3Boolean early,
                                         const fmi3ValueReference req[], size_t nreq, fmi3InstanceEnvironment env,
                                         fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback upd) {
    if (!token || strcmp(token, TOKEN) != 0 || eventModeUsed) return NULL;
    Inst *m = (Inst *)calloc(1, sizeof(Inst));
    if (!m) return NULL;
    m->env = env;
    m->log = log;
    osc_reset(&m->o);
    return m;
}
void fmi3FreeInstance(fmi3Instance i) { free(i); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance i, fmi3Boolean td, fmi3Float64 tol, fmi3Float64 t0, fmi3Boolean sd, fmi3Float64 ts) {
    Inst *m = (Inst *)i;
    if (!m || m->o.mode != MODE_INSTANTIATED) return fmi3Error;
    m->o.time = t0;
    m->o.mode = MODE_INIT;
    return fmi3OK;
}
fmi3Status fmi3ExitInitializationMode(fmi3Instance i) {
    Inst *m = (Inst *)i;
    char why[128];
    if (!m || m->o.mode != MODE_INIT) return fmi3Error;
    return osc_exit_init(&m->o, why) ? fail(i, why) : fmi3OK;
}
fmi3Status fmi3Terminate(fmi3Instance i) { if (!i) return fmi3Error; ((Inst *)i)->o.mode = MODE_TERMINATED; return fmi3OK; }
fmi3Status fmi3Reset(fmi3Instance i) { if (!i) return fmi3Error; osc_reset(&((Inst *)i)->o); return fmi3OK; }

fmi3Status fmi3GetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Float64 v[], size_t nv) {
    Inst *m = (Inst *)i;
    if (!m || nv != n) return fmi3Error;
    for (size_t k = 0; k < n; k++) if (osc_get(&m->o, vr[k], &v[k])) return fail(i, "unknown value reference");
    return fmi3OK;
}
fmi3Status fmi3SetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Float64 v[], size_t nv) {
    Inst *m = (Inst *)i;
    char why[128];
    if (!m || nv != n) return fmi3Error;
    for (size_t k = 0; k < n; k++) if (osc_set(&m->o, vr[k], v[k], why)) return fail(i, why);
    return fmi3OK;
}

fmi3Status fmi3GetFMUState(fmi3Instance i, fmi3FMUState *s) {
    Inst *m = (Inst *)i;
    if (!m || !s) return fmi3Error;
    if (!*s) *s = malloc(sizeof(Osc));
    if (!*s) return fmi3Error;
    memcpy(*s, &m->o, sizeof(Osc));
    return fmi3OK;
}
fmi3Status fmi3SetFMUState(fmi3Instance i, fmi3FMUState s) {
    if (!i || !s) return fmi3Error;
    memcpy(&((Inst *)i)->o, s, sizeof(Osc));
    return fmi3OK;
}
fmi3Status fmi3FreeFMUState(fmi3Instance i, fmi3FMUState *s) { if (s) { free(*s); *s = NULL; } return fmi3OK; }

fmi3Status fmi3DoStep(fmi3Instance i, fmi3Float64 t, fmi3Float64 h, fmi3Boolean nsp, fmi3Boolean *ev, fmi3Boolean *term,
                      fmi3Boolean *early, fmi3Float64 *last) {
    Inst *m = (Inst *)i;
    if (!m || m->o.mode != MODE_STEP) return fmi3Error;
    osc_do_step(&m->o, t, h);
    *ev = fmi3False; *term = fmi3False; *early = fmi3False; *last = t + h;
    return fmi3OK;
}
