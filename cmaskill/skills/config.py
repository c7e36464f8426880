"""Settings of ``cmaskill train-skills``: ``TrainSkillsConfig`` and the selector's ``SelectorConfig``
(light: no torch import, so the CLI builds the command's options from these fields at start-up;
cmaskill.skills.train_skills and cmaskill.skills.selector run them)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill.skills.budget import BUDGET_MODES
from cmaskill.skills.labels import EXPERT
from cmaskill.skills.switching import SwitchRule
from cmaskill.train_config import TrainConfig
from cmaskill_sim import names

MODALITY_MODES: tuple[str, ...] = ("all", "attention", "importance")


def default_threshold(n_modalities: int) -> float:
    """Half the uniform share: ``1 / (2 N)``."""
    return 1.0 / (2.0 * n_modalities)


@dataclass
class SelectionRule:
    """How modalities are selected per skill (saved as JSON in each skill's config).

    threshold: keep modalities whose mean importance within the skill is >= threshold; ``None`` means
        ``1 / (2 N)`` for the N modalities in the attention file.
    """

    threshold: float | None = None

    def __post_init__(self) -> None:
        if self.threshold is not None and not (0.0 < float(self.threshold) <= 1.0):
            raise UserError(f"threshold={self.threshold} must be in (0, 1] (importances sum to 1)")

    def resolved(self, n_modalities: int) -> float:
        return default_threshold(n_modalities) if self.threshold is None else float(self.threshold)


@dataclass
class SelectorConfig:
    """Selector architecture and training.

    features: observation modalities used (names.MODALITIES; cameras enter as small grey thumbnails).
    obs_steps: steps of observation history (same as the policies, 2).
    progress: append the progress prior t / mean demo length.
    hidden: MLP hidden widths. epochs, batch_size, lr, weight_decay, seed: training.
    switch: the switching rule used online (and to score validation demos offline).
    """

    features: tuple[str, ...] = helped(
        (names.PROPRIO, names.TACTILE), help="Selector inputs (comma list of modalities)."
    )
    obs_steps: int = 2
    progress: bool = helped(False, help="Give the selector the elapsed-time prior.")
    hidden: tuple[int, ...] = (256, 256)
    epochs: int = 30
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    switch: SwitchRule = field(default_factory=SwitchRule)

    def __post_init__(self) -> None:
        self.features = tuple(self.features)
        self.hidden = tuple(int(h) for h in self.hidden)
        if isinstance(self.switch, Mapping):
            self.switch = SwitchRule(**self.switch)
        bad = [f for f in self.features if f not in names.MODALITIES]
        if bad or not self.features:
            raise UserError(
                f"selector features={list(self.features)} invalid; choose from {list(names.MODALITIES)}"
            )
        for fld in ("obs_steps", "epochs", "batch_size"):
            if int(getattr(self, fld)) < 1:
                raise UserError(f"selector {fld}={getattr(self, fld)} must be >= 1")
        if any(h < 1 for h in self.hidden):
            raise UserError(f"selector hidden={list(self.hidden)} must be positive widths")
        if not self.lr > 0:
            raise UserError(f"selector lr={self.lr} must be > 0")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["features"] = list(self.features)
        d["hidden"] = list(self.hidden)
        return d


@dataclass
class TrainSkillsConfig:
    """Settings of one ``cmaskill train-skills`` run (JSON-able, validated). The fields made with
    ``helped`` are the command's options, their help text the option's.

    total_steps: with --init-from, the skills by default share the baseline's steps minus the init
        run's (equal budget; from scratch as the paper: 6 x 200 k = 1.2 M).
    budget ``matched``: the whole-trajectory run's primitive balance is read from --baseline, else
        --init-from, else the preset (cmaskill.skills.budget).
    modalities: the selection rules are in cmaskill.skills.selection.
    init_from: every skill uses the init run's modalities or a subset, and (unless train_options sets
        lr) the learning rate the init run's schedule continues at.
    preset, batch_size, device, seed, image_encoder, r3m_weights: passed to each skill's
        ``cmaskill train``; train_options: further TrainConfig fields (JSON-able).
    compare_windows: at most this many validation windows per primitive for the comparison.
    resume: the selector is trained again (it seeds itself, so it comes out the same): the result
        equals an uninterrupted run's.
    """

    data: str = helped(help="Demo file (HDF5) from `cmaskill collect`.")
    labels: str = helped(
        EXPERT, help="'expert' (the expert's primitives) or a segments.h5 from `cmaskill segment`."
    )
    total_steps: int | None = helped(
        None,
        help="Steps over all skills (default: the --baseline's minus the --init-from run's; with "
        "--init-from alone half its steps; else the preset's).",
    )
    budget: str = helped(
        "equal",
        help="Split of the steps: equal (paper, the recipe) or matched to the updates the "
        "whole-trajectory run spends on each skill's frames.",
    )
    modalities: str = helped(
        "all",
        help="all | attention | importance | a comma list (e.g. proprio,tactile) for every skill.",
    )
    attention: str | None = helped(
        None, help="attention.h5 from `cmaskill attend` (for --modalities attention)."
    )
    threshold: float | None = helped(
        None, help="Keep modalities with mean importance >= T in a skill (default 1/(2N))."
    )
    importance: str | None = helped(
        None,
        help="importance.json from `cmaskill importance` on the same data and labels (for --modalities importance).",
    )
    tolerance: float | None = helped(
        None,
        help="--modalities importance: drop a modality when masking it (and the ones dropped with it) "
        "costs less than this fraction of the skill's loss (default 0.02).",
    )
    baseline: str | None = helped(None, help="Run dir of the whole-trajectory policy to compare against.")
    init_from: str | None = helped(
        None,
        help="Start every skill policy from this finished run (pretrain, then specialise: the recipe "
        "that assembles best). Its steps count in the total; the skills continue at the learning rate "
        "its schedule reaches when stretched to the total. Skills may see a subset of its modalities.",
    )
    out: str = helped("runs/skills", help="Output run directory.")
    preset: str = helped("cpu", help="Training preset of each skill policy: cpu or paper.")
    batch_size: int | None = helped(None, help="Batch size (default: the preset's).")
    device: str = helped("auto", help="auto, cpu or cuda.")
    seed: int = helped(0, help="Seed of every skill run and the selector.")
    image_encoder: str | None = helped(None, help="conv or r3m (default: the preset's).")
    r3m_weights: str | None = helped(None, help="R3M checkpoint file (for --image-encoder r3m).")
    train_options: dict[str, Any] = helped(
        help="Extra TrainConfig fields as JSON, e.g. '{\"eval_every\": 100}'.", default_factory=dict
    )
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    compare_windows: int = 256
    compare_draws: int = helped(
        8, help="Noise draws per validation window in the --baseline comparison (same for both sides)."
    )
    resume: bool = helped(
        False,
        help="Keep finished skill runs and continue unfinished ones bit for bit (the selector is retrained).",
    )

    def __post_init__(self) -> None:
        if isinstance(self.selector, Mapping):
            self.selector = SelectorConfig(**self.selector)
        if self.total_steps is not None and (
            int(self.total_steps) != self.total_steps or self.total_steps < 1
        ):
            raise UserError(f"total_steps={self.total_steps} must be a positive integer")
        if self.budget not in BUDGET_MODES:
            raise UserError(f"budget={self.budget!r} must be one of {', '.join(BUDGET_MODES)}")
        if self.modalities not in MODALITY_MODES:
            mods = [m.strip() for m in self.modalities.split(",") if m.strip()]
            bad = [m for m in mods if m not in names.MODALITIES]
            if bad or not mods:
                raise UserError(
                    f"modalities={self.modalities!r}: use 'all', 'attention' or a comma list of "
                    f"{', '.join(names.MODALITIES)}"
                )
        if self.modalities == "attention" and not self.attention:
            raise UserError("modalities=attention needs --attention attention.h5 (from `cmaskill attend`)")
        if self.modalities == "importance" and not self.importance:
            raise UserError(
                "modalities=importance needs --importance importance.json (from `cmaskill importance`)"
            )
        if self.tolerance is not None and not 0.0 < float(self.tolerance) < 1.0:
            raise UserError(f"--tolerance {self.tolerance} must be in (0, 1): a fraction of the skill's loss")
        SelectionRule(self.threshold)  # validates the threshold
        if int(self.compare_windows) < 1:
            raise UserError(f"compare_windows={self.compare_windows} must be >= 1")
        if int(self.compare_draws) != self.compare_draws or self.compare_draws < 1:
            raise UserError(f"compare_draws={self.compare_draws} must be a positive integer")
        try:
            json.dumps(self.train_options)
        except TypeError:
            raise UserError(f"train_options must be JSON-able, got {self.train_options!r}") from None
        # fields train-skills sets itself per skill must not be overridden through train_options
        owned = {
            "data",
            "modalities",
            "steps",
            "out",
            "label_subset",
            "labels",
            "name",
            "resume",
            "init_from",
        }
        clash = sorted(owned & set(self.train_options))
        if clash:
            raise UserError(f"train_options may not set {clash}; train-skills sets them per skill")
        unknown = sorted(set(self.train_options) - {f.name for f in fields(TrainConfig)})
        if unknown:
            raise UserError(f"train_options has unknown TrainConfig fields {unknown}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["selector"] = self.selector.to_dict()
        return d
