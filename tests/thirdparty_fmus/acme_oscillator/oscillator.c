#include <stdio.h>
#include "oscillator.h"

void osc_reset(Osc *o) {
    o->time = 0.0; o->pos = 1.0; o->vel = 0.0; o->force = 0.0;
    o->mass = 1.0; o->k = 4.0; o->c = 0.4;
    o->mode = MODE_INSTANTIATED;
}

static void deriv(const Osc *o, double p, double v, double *dp, double *dv) {
    *dp = v;
    *dv = (o->force - o->k * p - o->c * v) / o->mass;
}

int osc_get(const Osc *o, unsigned vr, double *v) {
    double dp, dv;
    deriv(o, o->pos, o->vel, &dp, &dv);
    switch (vr) {
    case VR_TIME: *v = o->time; return 0;
    case VR_POS: *v = o->pos; return 0;
    case VR_VEL: *v = o->vel; return 0;
    case VR_FORCE: *v = o->force; return 0;
    case VR_MASS: *v = o->mass; return 0;
    case VR_K: *v = o->k; return 0;
    case VR_C: *v = o->c; return 0;
    case VR_DPOS: *v = dp; return 0;
    case VR_DVEL: *v = dv; return 0;
    default: return 1;
    }
}

int osc_set(Osc *o, unsigned vr, double v, char *why) {
    if (vr == VR_FORCE) { o->force = v; return 0; }
    if (o->mode == MODE_STEP) { snprintf(why, 128, "variable %u can only be set before initialisation", vr); return 1; }
    switch (vr) {
    case VR_POS: o->pos = v; return 0;
    case VR_VEL: o->vel = v; return 0;
    case VR_MASS: o->mass = v; return 0;
    case VR_K: o->k = v; return 0;
    case VR_C: o->c = v; return 0;
    default: snprintf(why, 128, "variable %u cannot be set", vr); return 1;
    }
}

int osc_exit_init(Osc *o, char *why) {
    if (!(o->mass > 0.0)) { snprintf(why, 128, "mass must be positive, got %g", o->mass); return 1; }
    o->mode = MODE_STEP;
    return 0;
}

void osc_do_step(Osc *o, double t, double h) {
    (void)t;
    const double end = t + h;
    while (o->time + H_FIXED < end + 1e-12) { /* Reference-FMU style: no partial internal step */
        double p = o->pos, v = o->vel, k1p, k1v, k2p, k2v, k3p, k3v, k4p, k4v, s = H_FIXED;
        deriv(o, p, v, &k1p, &k1v);
        deriv(o, p + 0.5 * s * k1p, v + 0.5 * s * k1v, &k2p, &k2v);
        deriv(o, p + 0.5 * s * k2p, v + 0.5 * s * k2v, &k3p, &k3v);
        deriv(o, p + s * k3p, v + s * k3v, &k4p, &k4v);
        o->pos = p + s / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p);
        o->vel = v + s / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v);
        o->time += H_FIXED;
    }
}
