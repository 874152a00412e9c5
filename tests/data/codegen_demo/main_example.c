/* main_example.c: feed samples of a 100 Hz sine to the RBF feedforward and the
 * online update law, print the results. Written by piezo_opt.codegen.
 *
 * Per control sample k:
 *   1. raw features X = [r, v, a, jerk] of the reference (um, um/s, um/s^2, um/s^3);
 *   2. rbf_feedforward(X, scaling, theta)     -> u_ff (V, saturated) and scaled x;
 *   3. the feedback u_fb from the error, U = u_ff + u_fb (here a synthetic target);
 *   4. rbf_update(theta, x, U, eta, lam)     -> theta_next, U_n, status.
 * theta_next must not alias theta: two buffers are swapped after each update.
 * No heap allocation: every array is static or on the stack.
 */
#include <math.h>
#include <stdio.h>

#include "rbf_config.h"
#include "rbf_feedforward.h"
#include "rbf_params.h"
#include "rbf_update.h"

#define N_PERIODS 20
#define SAMPLES_PER_PERIOD 200 /* 100 Hz at 20 kHz */

static rbf_real theta_a[RBF_N_THETA], theta_b[RBF_N_THETA];

int main(void) {
  const double pi = 3.14159265358979323846;
  const double fs_hz = 20000.0, f_hz = 100.0, amp_um = 40.0, offset_um = 50.0;
  const double w = 2.0 * pi * f_hz;
  const rbf_real eta[3] = {1e-3f, 1e-3f, 2e-2f}; /* learning rates (C, b, w) */
  const rbf_real lam[3] = {0, 0, 1e-6f};         /* regularisation (C, b, w) */
  rbf_real *theta = theta_a, *theta_next = theta_b, *tmp;
  rbf_real X[RBF_N_FEATURES], x[RBF_N_FEATURES], u_ff, u_target, u_n, status;
  const casadi_real *ff_arg[RBF_FF_SZ_ARG];
  casadi_real *ff_res[RBF_FF_SZ_RES];
  const casadi_real *up_arg[RBF_UPDATE_SZ_ARG];
  casadi_real *up_res[RBF_UPDATE_SZ_RES];
  int k, i, n_bad = 0, n = N_PERIODS * SAMPLES_PER_PERIOD;
  double sse = 0.0;

  for (i = 0; i < RBF_N_THETA; ++i) theta[i] = RBF_THETA0[i];
  printf("RBF code: J = %d, precision %s, params %s\n", RBF_N_HIDDEN, RBF_PRECISION,
         RBF_PARAMS_TRAINED ? "trained" : "demo");
  printf("%6s %12s %10s %10s\n", "period", "rms(U-U_n)V", "u_ff_V", "rejected");
  for (k = 0; k < n; ++k) {
    double t = k / fs_hz, c = cos(w * t), s = sin(w * t);
    X[0] = (rbf_real)(offset_um - amp_um * c);
    X[1] = (rbf_real)(amp_um * w * s);
    X[2] = (rbf_real)(amp_um * w * w * c);
    X[3] = (rbf_real)(-amp_um * w * w * w * s);

    ff_arg[0] = X; ff_arg[1] = RBF_SCALING; ff_arg[2] = theta;
    ff_res[0] = &u_ff; ff_res[1] = x;
    rbf_feedforward(ff_arg, ff_res, 0, 0, 0);

    /* stand-in for u_ff + u_fb of a real loop: a smooth function of the reference */
    u_target = (rbf_real)((double)X[0] / 10.0 + 0.3 * s);

    up_arg[0] = theta; up_arg[1] = x; up_arg[2] = &u_target; up_arg[3] = eta; up_arg[4] = lam;
    up_res[0] = theta_next; up_res[1] = &u_n; up_res[2] = &status;
    rbf_update(up_arg, up_res, 0, 0, 0);
    if (status != RBF_STATUS_OK) ++n_bad;
    tmp = theta; theta = theta_next; theta_next = tmp;

    sse += ((double)u_target - (double)u_n) * ((double)u_target - (double)u_n);
    if ((k + 1) % SAMPLES_PER_PERIOD == 0) {
      printf("%6d %12.6f %10.5f %10d\n", (k + 1) / SAMPLES_PER_PERIOD,
             sqrt(sse / SAMPLES_PER_PERIOD), (double)u_ff, n_bad);
      sse = 0.0;
    }
  }
  printf("updates: %d, rejected: %d\n", n, n_bad);
  return 0;
}
