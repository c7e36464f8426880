"""The HDF5 demo-file layout (robomimic-compatible) in one place: group, dataset and attribute names.

Layout::

    data/                       attrs: total, env_args (JSON), format_version, attempts, failures,
                                       primitive_names (JSON), collect_settings (JSON), action_units
      demo_<i>/                 attrs: num_samples, seed, attempt, success, source
        actions   (N, 10) float32   absolute end-effector targets in env units (NOT in [-1, 1])
        rewards   (N,)    float32
        dones     (N,)    uint8
        states    (N, S)  float64   env.get_state() before step t (restores obs t)
        primitive (N,)    int64     expert label, index into primitive_names
        deliberate (N,)   uint8     1 on the steps of a mistake made on purpose (collect --recovery);
                                    only in demos that have one
        obs/<key> (N, ...)          names.CAMERAS uint8 HWC, proprio/tactile/parts_poses float32
    mask/train, mask/valid      byte-string arrays of demo names (about 90/10 by demo, seeded)
    mask/failed                 only when failed episodes are kept
"""

from __future__ import annotations

from cmaskill_sim import names

FORMAT_VERSION = 1  # bump on any incompatible change to this layout

# ---- groups -------------------------------------------------------------------------------------
DATA = "data"
MASK = "mask"
OBS = "obs"
DEMO_PREFIX = "demo_"

# ---- per-demo datasets --------------------------------------------------------------------------
ACTIONS = "actions"
REWARDS = "rewards"
DONES = "dones"
STATES = "states"
PRIMITIVE = "primitive"
DELIBERATE = "deliberate"  # (N,) uint8, only in demos with a deliberate mistake (collect --recovery)
DEMO_DATASETS: tuple[str, ...] = (ACTIONS, REWARDS, DONES, STATES, PRIMITIVE)

# Observation keys a collected file holds, in storage order (images first).
OBS_KEYS: tuple[str, ...] = (*names.CAMERAS, names.PROPRIO, names.TACTILE, names.PARTS_POSES)

# ---- attributes ---------------------------------------------------------------------------------
NUM_SAMPLES = "num_samples"  # per demo (robomimic)
DEMO_SEED = "seed"  # per demo: the env/expert seed that produced it
DEMO_ATTEMPT = "attempt"  # per demo: attempt index (seed = collect seed + attempt)
DEMO_SUCCESS = "success"  # per demo: bool
# per demo: what made it, the name of the collect source (demo files written before 2026-12-21 lack it;
# ``cmaskill.data.files.demo_source`` infers theirs)
DEMO_SOURCE = "source"
SOURCE_EXPERT = "expert"  # the scripted expert from reset to the end (collect)
SOURCE_TAKEOVER = "takeover"  # a learned policy's episode finished by the expert (collect --takeover)
SOURCE_POLICY = "policy"  # a learned policy's own successful episode (cmaskill improve)
SOURCE_SNIPPET = "snippet"  # a short expert correction near the insertion (collect --snippets)

TOTAL = "total"  # data attr (robomimic): sum of num_samples over demos
ENV_ARGS = "env_args"  # data attr (robomimic): JSON {env_name, type, env_kwargs, ...}
FORMAT_VERSION_ATTR = "format_version"
ATTEMPTS = "attempts"  # episodes run (in attempt order) to produce the demos in the file
FAILURES = "failures"  # of those, how many did not succeed
PRIMITIVE_NAMES = "primitive_names"  # JSON list, index = label value
COLLECT_SETTINGS = "collect_settings"  # JSON of everything that determines the demos (resume check)
ACTION_UNITS = "action_units"
ACTION_UNITS_NOTE = (
    "env units: absolute end-effector target pos (m, robot base frame) | rot6d (first two rows of R) | "
    "gripper; NOT normalised to [-1, 1] - normalisation belongs to the policy"
)

# ---- masks --------------------------------------------------------------------------------------
TRAIN = "train"
VALID = "valid"
FAILED = "failed"
VALID_FRACTION = 0.1

# robomimic's EnvType.GYM_TYPE: the env is a Gymnasium env made from env_name.
ROBOMIMIC_GYM_TYPE = 2


def demo_name(index: int) -> str:
    """``demo_<index>``, the robomimic demo group name."""
    return f"{DEMO_PREFIX}{index}"


def demo_index(name: str) -> int:
    """Inverse of :func:`demo_name`; raises ValueError for names that are not ``demo_<int>``."""
    if not name.startswith(DEMO_PREFIX):
        raise ValueError(f"not a demo name: {name!r}")
    return int(name[len(DEMO_PREFIX) :])


def sorted_demo_names(keys: object) -> list[str]:
    """The ``demo_<int>`` names among ``keys``, sorted by their integer (robomimic order)."""
    found = []
    for key in keys:  # type: ignore[attr-defined]
        try:
            found.append((demo_index(str(key)), str(key)))
        except ValueError:
            continue
    return [name for _, name in sorted(found)]
