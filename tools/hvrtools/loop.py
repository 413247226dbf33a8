"""What the training scripts share: one optimiser step, resumable checkpoints (atomic), progress text."""
import os
import time

import torch


def step(opt, sched, loss):
    """zero_grad, backward, step the optimiser and the schedule; returns the loss as a float."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    return float(loss)


def save_checkpoint(path, done, model, opt, sched, **extra):
    """Model, optimiser and schedule state after `done` steps (+ extra entries), written atomically."""
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": done, **extra}, path + ".tmp")
    os.replace(path + ".tmp", path)


def resume(path, model, opt, sched, what):
    """Loads a checkpoint of save_checkpoint into model/opt/sched when `path` exists; returns its dict
    (step 0 and nothing else when there is none)."""
    if not path or not os.path.exists(path):
        return {"step": 0}
    s = torch.load(path)
    model.load_state_dict(s["model"])
    opt.load_state_dict(s["opt"])
    sched.load_state_dict(s["sched"])
    print(f"resumed {what} at step {s['step']} from {path}", flush=True)
    return s


def eta(t0, done, start, total):
    """'<elapsed> s, ETA <remaining> s' from the steps done since `start`."""
    el = time.time() - t0
    return f"{el:.0f} s, ETA {el / max(done - start, 1) * (total - done):.0f} s"
