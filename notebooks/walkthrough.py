# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # From stage to trained network to exported C
#
# A walkthrough of piezo_opt on the built-in stage: characterise it, design the feedback
# loop, collect closed-loop data, train the RBF feedforward offline (IPOPT), compare it with
# PID only, and export the online learning law as C code. Set `PIEZO_OPT_QUICK=1` for a
# fast run with reduced settings.

# %%
import io
import os
import tempfile

from IPython.display import Image, display

from piezo_opt.closed_loop import simulate
from piezo_opt.control.design import design_for_stage
from piezo_opt.models.network import RBFNetwork
from piezo_opt.plant.characterise import hysteresis_loop
from piezo_opt.plant.stage import PiezoStage
from piezo_opt.plotting.loop import plot_loop
from piezo_opt.plotting.tracking import plot_tracking
from piezo_opt.signals import trajectories
from piezo_opt.training.dataset import dataset_from_runs, training_runs

QUICK = os.environ.get("PIEZO_OPT_QUICK") == "1"


def show(fig):
    """Show a matplotlib figure inline as PNG, whatever the backend."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    display(Image(buf.getvalue()))


# %% [markdown]
# ## The stage
# Stroke and hysteresis loop width of a full-range 1 Hz drive (µm, fraction of the stroke).

# %%
stage = PiezoStage(seed=0)
loop = hysteresis_loop(stage, 1.0, n_periods=2)
print(f"stroke {loop.stroke_um:.1f} µm, loop width {100 * loop.loop_width:.1f} %")

# %% [markdown]
# ## Feedback design with python-control

# %%
design = design_for_stage(stage)
print(
    f"bandwidth {design.bandwidth_hz:.0f} Hz, GM {design.gain_margin_db:.1f} dB, "
    f"PM {design.phase_margin_deg:.1f} deg"
)
models = stage.design_models()
show(plot_loop(design, list(models.values()), labels=list(models)))

# %% [markdown]
# ## Closed-loop data and offline training

# %%
runs = training_runs(stage, design.controller(), samples_per_freq=1000 if QUICK else 5000)
data = dataset_from_runs(runs, samples_per_run=1000 if QUICK else 5000)
net = RBFNetwork(max_iter=30 if QUICK else 150).fit(data.X, data.U)
print(net.fit_report_.summary())

# %% [markdown]
# ## OfflineRBFNN+FB against PID only at 10 Hz

# %%
traj = trajectories.sine(10.0)
pid_only = simulate(stage, traj, None, design.controller())
rbf_fb = simulate(stage, traj, net, design.controller())
show(plot_tracking([("PID", pid_only), ("OfflineRBFNN+FB", rbf_fb)], title="10 Hz"))

# %% [markdown]
# ## The online learning law as C code
# The generated files build without heap allocation; the model's parameters go into a C
# initialiser header.

# %%
from piezo_opt import codegen

out = tempfile.mkdtemp(prefix="piezo_opt_codegen_")
model_path = net.save(os.path.join(out, "model.json"))
generated = codegen.generate(out, n_hidden=net.n_hidden, model=model_path)
print(sorted(generated.files))
print(generated.sizes)
