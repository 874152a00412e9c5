/* rbf_params.h: parameters of the RBF feedforward, written by piezo_opt.codegen.
 * Source: {origin}.
 * theta = [C (J x 4, row-major: c_11 c_12 c_13 c_14 c_21 ...), b (J), w (J, V)]
 * scaling = [center (4), half_range (4)] of [r um, v um/s, a um/s^2, jerk um/s^3]
 */
#ifndef RBF_PARAMS_H
#define RBF_PARAMS_H

#include "rbf_config.h"

#define RBF_PARAMS_TRAINED {trained}

{theta0}
{scaling}
/* regularisation of the offline fit (C, b, w), a starting point for lam */
{lam_offline}
#endif /* RBF_PARAMS_H */
