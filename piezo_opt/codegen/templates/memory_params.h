/* memory_params.h: parameters of the memory feedforward, written by
 * piezo_opt.codegen from a trained model (MemoryRBFNetwork.save JSON).
 * MEMORY_COEF (V per regressor), regressors in this order:
{regressor_names}
 *   (rho = (r - center_um) / half_range_um, vs = speed_um_per_s, p_k the play
 *   operator of threshold h_k um)
 * MEMORY_THRESHOLDS = h_k (um); MEMORY_TAIL_SCALING = [center_um, half_range_um,
 *   speed_um_per_s]
 * residual network (MEMORY_N_HIDDEN > 0): MEMORY_THETA = [C (J x 4, row-major),
 *   b (J), w (J, V)], MEMORY_SCALING = [center (4), half_range (4)]
 */
#ifndef MEMORY_PARAMS_H
#define MEMORY_PARAMS_H

#include "rbf_config.h"

{coef}
{thresholds}
{tail_scaling}{residual}
#endif /* MEMORY_PARAMS_H */
