"""A pose prior written for hvr (no MANO data): natural key poses of the 15 hand joints, expanded by
finger-level composition and interpolation within joint limits.

Convention: flat-hand relative axis-angles (radians) of joints 1..15 in MANO order (index 1-3, middle
1-3, pinky 1-3, ring 1-3, thumb 1-3) for hands in the frame of hvr's default (WebXR) hand: fingers
along -y, palm normal along x, flexion of the four fingers about +z. The thumb flexes about an axis
between +z and -y.
"""
import numpy as np

FINGERS = {"index": [0, 1, 2], "middle": [3, 4, 5], "pinky": [6, 7, 8], "ring": [9, 10, 11], "thumb": [12, 13, 14]}
FLEX = np.array([0.0, 0.0, 1.0])
THUMB_FLEX = np.array([0.0, -0.5, 0.85]) / np.linalg.norm([0.0, -0.5, 0.85])
LIMIT = np.array([1.6, 1.9, 1.4])  # max flexion per segment (proximal, middle, distal), radians


def _finger(curl, thumb=False):
    """3 joints x 3 axis-angles for a finger curled by `curl` in [0, 1] (plus a little spread at 0)."""
    axis = THUMB_FLEX if thumb else FLEX
    return np.stack([axis * (curl * l) for l in (LIMIT * (0.6 if thumb else 1.0))])


def key_poses():
    """Documented key poses (name -> 15x3): open, relaxed, fist, point, pinch, ok, thumbs_up, peace."""
    def pose(**curls):
        out = np.zeros((15, 3))
        for f, idx in FINGERS.items():
            out[idx] = _finger(curls.get(f, 0.0), thumb=f == "thumb")
        return out
    return {
        "open": pose(),
        "relaxed": pose(index=0.15, middle=0.2, ring=0.25, pinky=0.3, thumb=0.1),
        "fist": pose(index=0.95, middle=0.95, ring=0.95, pinky=0.95, thumb=0.7),
        "point": pose(index=0.0, middle=0.9, ring=0.9, pinky=0.9, thumb=0.6),
        "pinch": pose(index=0.45, middle=0.1, ring=0.15, pinky=0.2, thumb=0.5),
        "ok": pose(index=0.55, middle=0.05, ring=0.05, pinky=0.05, thumb=0.55),
        "thumbs_up": pose(index=0.95, middle=0.95, ring=0.95, pinky=0.95, thumb=0.0),
        "peace": pose(index=0.0, middle=0.0, ring=0.9, pinky=0.9, thumb=0.6),
    }


def sample(rng, n):
    """n augmented poses (n x 45): each finger from an independently drawn key pose (finger-level
    composition), two compositions blended with alpha ~ U(0,1), clipped to the joint limits."""
    keys = np.stack(list(key_poses().values()))
    out = np.zeros((n, 15, 3))
    for i in range(n):
        comp = []
        for _ in range(2):
            p = np.zeros((15, 3))
            for idx in FINGERS.values():
                p[idx] = keys[rng.integers(len(keys))][idx]
            comp.append(p)
        a = rng.random()
        p = (1 - a) * comp[0] + a * comp[1]
        ang = np.linalg.norm(p, axis=1, keepdims=True)
        lim = np.tile(LIMIT, 5)[:, None]
        out[i] = np.where(ang > lim, p * lim / np.maximum(ang, 1e-9), p)
    return out.reshape(n, 45).astype(np.float32)
