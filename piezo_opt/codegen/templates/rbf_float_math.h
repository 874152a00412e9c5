/* rbf_float_math.h: map the double math calls of CasADi's generated code to their
 * float versions (casadi_real = float alone still calls double exp, pow, ...). */
#ifndef RBF_FLOAT_MATH_H
#define RBF_FLOAT_MATH_H
#include <math.h>
{defines}
#endif /* RBF_FLOAT_MATH_H */
