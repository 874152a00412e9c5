/* memory feedforward (memory_feedforward.h, memory_params.h) */
#define RBF_HAS_MEMORY 1
#define MEMORY_N_PLAY {n_play}             /* play operators m */
#define MEMORY_N_COEF {n_coef}            /* 7 + 3m tail coefficients */
#define MEMORY_N_HIDDEN {n_hidden}           /* residual nodes J (0: the tail alone) */
#define MEMORY_N_THETA {n_theta}
#define MEMORY_U_MIN_V {u_min_v}
#define MEMORY_U_MAX_V {u_max_v}
#define MEMORY_SZ_ARG {sz_arg}
#define MEMORY_SZ_RES {sz_res}
#define MEMORY_SZ_IW {sz_iw}
#define MEMORY_SZ_W {sz_w}

