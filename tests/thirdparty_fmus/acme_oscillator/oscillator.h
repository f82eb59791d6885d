/* Acme forced oscillator: m pos'' = force - k pos - c pos', integrated with a FIXED internal RK4 step. */
#ifndef ACME_OSCILLATOR_H
#define ACME_OSCILLATOR_H

#define H_FIXED 0.01 /* the internal step: communication steps advance by whole internal steps only */

enum { VR_TIME = 0, VR_POS = 10, VR_VEL = 11, VR_FORCE = 20, VR_MASS = 30, VR_K = 31, VR_C = 32, VR_DPOS = 40, VR_DVEL = 41 };
enum { MODE_INSTANTIATED, MODE_INIT, MODE_STEP, MODE_TERMINATED };

typedef struct {
    double time, pos, vel, force, mass, k, c;
    int mode;
} Osc;

void osc_reset(Osc *o);
int osc_get(const Osc *o, unsigned vr, double *v);       /* 0 ok, else error */
int osc_set(Osc *o, unsigned vr, double v, char *why);    /* 0 ok, else error (why: message) */
int osc_exit_init(Osc *o, char *why);
void osc_do_step(Osc *o, double t, double h);              /* whole internal steps up to t + h */

#endif
