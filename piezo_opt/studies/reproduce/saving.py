"""The offline models a study saves: :data:`MODEL_FILES`, :func:`save_models` (JSON)."""

from __future__ import annotations

from pathlib import Path

from piezo_opt.studies.generalisation import MEMORY_ROW
from piezo_opt.studies.reproduce.context import StudyContext
from piezo_opt.studies.reproduce.table3 import PAPER_NETWORK_ROW

__all__ = [
    "MODEL_FILES",
    "save_models",
]

#: Files :func:`save_models` writes: the offline network, the paper's size, the memory model.
MODEL_FILES = {
    "OfflineRBFNN+FB": "offline_network.json",
    PAPER_NETWORK_ROW: "paper_network.json",
    MEMORY_ROW: "memory_feedforward.json",
}


def save_models(out_dir: str | Path, ctx: StudyContext) -> dict[str, str]:
    """Save the study's offline models as JSON in ``out_dir`` (atomic writes).

    ``piezo-opt codegen --model`` and ``piezo-opt memory play --model`` read them; the paper's
    size is written only when it is another model than the chosen network.

    Returns
    -------
    dict
        ``{row: file name}`` of the files written.
    """
    out = Path(out_dir)
    models = {
        "OfflineRBFNN+FB": ctx.network,
        PAPER_NETWORK_ROW: ctx.paper_network if ctx.paper_network is not ctx.network else None,
        MEMORY_ROW: ctx.memory_network,
    }
    written = {}
    for row, model in models.items():
        if model is not None:
            model.save(out / MODEL_FILES[row])
            written[row] = MODEL_FILES[row]
    return written
