/* rbf_config.h: sizes and constants of the generated RBF code (piezo_opt.codegen) */
#ifndef RBF_CONFIG_H
#define RBF_CONFIG_H

#ifndef casadi_real
#define casadi_real {precision}
#endif
typedef casadi_real rbf_real;

#define RBF_PRECISION "{precision}"
#define RBF_N_HIDDEN {n_hidden}            /* J */
#define RBF_N_FEATURES {n_features}           /* r, v, a, jerk */
#define RBF_N_THETA {n_theta}            /* 4J centres, J widths, J weights */
#define RBF_N_SCALING {n_scaling}            /* center (4), half_range (4) */
#define RBF_COMPRESS "{compress}"       /* compression of scaled v, a, jerk */
#define RBF_B_MIN {b_min}
#define RBF_B_MAX {b_max}
#define RBF_U_MIN_V {u_min_v}
#define RBF_U_MAX_V {u_max_v}

/* status returned by rbf_update in res[2] */
#define RBF_STATUS_OK {status_ok}                /* step applied */
#define RBF_STATUS_NONFINITE_INPUT {status_input}   /* NaN/inf in x, U, eta, lam: theta kept */
#define RBF_STATUS_NONFINITE_RESULT {status_result}  /* NaN/inf in theta, step, U_n: theta kept */

/* static work sizes (pointer slots and work entries): no heap is used */
#define RBF_UPDATE_SZ_ARG {update_sz_arg}
#define RBF_UPDATE_SZ_RES {update_sz_res}
#define RBF_UPDATE_SZ_IW {update_sz_iw}
#define RBF_UPDATE_SZ_W {update_sz_w}
#define RBF_FF_SZ_ARG {feedforward_sz_arg}
#define RBF_FF_SZ_RES {feedforward_sz_res}
#define RBF_FF_SZ_IW {feedforward_sz_iw}
#define RBF_FF_SZ_W {feedforward_sz_w}

{memory_config}#endif /* RBF_CONFIG_H */
