"""Figures: tracking, errors, the feedback loop, learning curves and the studies."""

from piezo_opt.plotting.hyper import plot_closed_loop, plot_cv_sse
from piezo_opt.plotting.learning import plot_convergence, plot_learning_curve
from piezo_opt.plotting.loop import plot_loop
from piezo_opt.plotting.robustness import (
    plot_error_distributions,
    plot_error_vs_parameter,
    plot_online_recovery,
)
from piezo_opt.plotting.tracking import (
    CONTROLLER_COLORS,
    controller_color,
    plot_errors,
    plot_tracking,
    plot_tracking_grid,
)

__all__ = [
    "CONTROLLER_COLORS",
    "controller_color",
    "plot_closed_loop",
    "plot_convergence",
    "plot_cv_sse",
    "plot_error_distributions",
    "plot_error_vs_parameter",
    "plot_errors",
    "plot_learning_curve",
    "plot_loop",
    "plot_online_recovery",
    "plot_tracking",
    "plot_tracking_grid",
]
