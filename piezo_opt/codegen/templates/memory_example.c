/* memory_example.c: run the memory feedforward over a 50 Hz sine (3 periods at 20 kHz)
 * and print it per period. Written by piezo_opt.codegen.
 *
 * The memory feedforward keeps state: the play operators z[MEMORY_N_PLAY] (um).
 *   start:           z[k] = r of the first reference sample, every k (the operators relaxed
 *                    there, as MemoryRBFNetwork.feedforward does);
 *   per sample:      memory_feedforward(X, z, coef, tail_scaling, thresholds
 *                    [, scaling, theta]) -> u_ff (V), z_next;  then z = z_next.
 * z_next may be z itself (the update in place, as below): each z[k] is read once, before
 * z_next[k] is written. Restart (z = r) whenever the reference restarts from rest.
 * No heap allocation: every array is static or on the stack.
 */
#include <math.h>
#include <stdio.h>

#include "rbf_config.h"
#include "memory_feedforward.h"
#include "memory_params.h"

#define N_PERIODS 3
#define SAMPLES_PER_PERIOD 400 /* 50 Hz at 20 kHz */

int main(void) {
  const double pi = 3.14159265358979323846;
  const double fs_hz = 20000.0, f_hz = 50.0, amp_um = 40.0, offset_um = 50.0;
  const double w = 2.0 * pi * f_hz;
  rbf_real X[RBF_N_FEATURES], z[MEMORY_N_PLAY], u_ff;
  const casadi_real *arg[MEMORY_SZ_ARG];
  casadi_real *res[MEMORY_SZ_RES];
  double lo = 1e30, hi = -1e30, sum = 0.0;
  int k, i, n = N_PERIODS * SAMPLES_PER_PERIOD;

  printf("memory feedforward: %d play operators, %d residual nodes, precision %s\n",
         MEMORY_N_PLAY, MEMORY_N_HIDDEN, RBF_PRECISION);
  printf("%6s %10s %10s %10s\n", "period", "min_V", "max_V", "mean_V");
  arg[2] = MEMORY_COEF; arg[3] = MEMORY_TAIL_SCALING; arg[4] = MEMORY_THRESHOLDS;
#if MEMORY_N_HIDDEN > 0
  arg[5] = MEMORY_SCALING; arg[6] = MEMORY_THETA;
#endif
  arg[0] = X; arg[1] = z;
  res[0] = &u_ff; res[1] = z; /* z_next = z: updated in place */
  for (k = 0; k < n; ++k) {
    double t = k / fs_hz, c = cos(w * t), s = sin(w * t);
    X[0] = (rbf_real)(offset_um - amp_um * c);
    X[1] = (rbf_real)(amp_um * w * s);
    X[2] = (rbf_real)(amp_um * w * w * c);
    X[3] = (rbf_real)(-amp_um * w * w * w * s);
    if (k == 0)
      for (i = 0; i < MEMORY_N_PLAY; ++i) z[i] = X[0]; /* relaxed at the first sample */
    memory_feedforward(arg, res, 0, 0, 0);

    if ((double)u_ff < lo) lo = (double)u_ff;
    if ((double)u_ff > hi) hi = (double)u_ff;
    sum += (double)u_ff;
    if ((k + 1) % SAMPLES_PER_PERIOD == 0) {
      printf("%6d %10.5f %10.5f %10.5f\n", (k + 1) / SAMPLES_PER_PERIOD, lo, hi,
             sum / SAMPLES_PER_PERIOD);
      lo = 1e30; hi = -1e30; sum = 0.0;
    }
  }
  printf("samples: %d\n", n);
  return 0;
}
