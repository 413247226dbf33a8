"""hvr's Python tools as one package: the HandAvatar model in PyTorch (model, build, mano_layer,
kinematics, st), the training recipe (fit and its stages pairof_pretrain, fit_avatar; skinning_opt),
synthetic data (make_synthetic, pose_prior, subset_interhand), evaluation (evaluate, edits, metrics).

Run a command as a module with tools/ on the path: `tools/hvr-tools fit ROOT ...` does that, as does
`PYTHONPATH=tools /usr/bin/python3 -m hvrtools.fit ROOT ...` (docs/training.md)."""
import os
import sys

REPO = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

# The shadow edits' bone groups (docs/editing.md), by the names hvr synth gives their ground truth
# (shading_without_<name>/; SynthOptions::unshadowGroups in core/data/synth.h).
EDIT_GROUPS = {"thumb": (13, 14, 15), "middle_ring": (5, 11)}


def hvr_binary():
    """The hvr CLI the tools call: $HVR_BIN, else the checkout's build/client/hvr, else `hvr` on PATH."""
    for c in (os.environ.get("HVR_BIN", ""), os.path.join(REPO, "build", "client", "hvr")):
        if c and os.path.exists(c):
            return c
    return "hvr"


def module_command(name):
    """argv that runs hvrtools.<name> in a child Python (same interpreter)."""
    return [sys.executable, "-m", f"{__name__}.{name}"]


def child_env():
    """The environment for module_command: this package importable whatever the child's cwd."""
    env = dict(os.environ)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env
