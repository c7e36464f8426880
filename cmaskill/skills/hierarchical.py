"""HierarchicalPolicy: the skill selector picks the active skill, that skill's policy acts.

Follows the evaluation runner's policy protocol (``reset``, ``select_action(obs) -> (10,)``,
``primitive``, ``last_attention``) so ``cmaskill rollout --hierarchical`` uses the same runner and JSON
as a flat policy; ``episode_stats()`` (the runner's per-episode ``policy_stats``) adds the skill sequence and the switch count.

On a switch the incoming skill policy is reset: its action queue is flushed (a chunk planned for the
previous skill is never executed under the new one). Its observation history is handed the steps the
previous skill ran (``prime``), because a skill's training windows start at its first step with the
observations before it, not with the first observation repeated.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from cmaskill.checkpoint_policy import (
    checkpoint_env_kwargs,
    effective_sampler,
    load_with_sampler,
    spec_device,
    split_mask,
    training_seeds,
)
from cmaskill.errors import UserError
from cmaskill.policy import DiffusionPolicy, PolicyConfig, check_mask, read_policy_config
from cmaskill.skills.selector import SkillSelector
from cmaskill.skills.switching import SkillSwitcher, SwitchRule
from cmaskill_sim import names

MANIFEST_FILE = "skills.json"
MANIFEST_VERSION = 1
HANDOVER_STEPS = 8  # observations kept to hand to an incoming skill (>= any skill's obs_steps - 1)


def policy_modalities(policy: Any) -> list[str] | None:
    """The modalities a loaded skill policy was built with (None when the object does not say)."""
    for owner in (policy, getattr(policy, "config", None)):
        mods = getattr(owner, "modalities", None)
        if mods is not None and not isinstance(mods, str):
            return list(mods)
    return None


class HierarchicalPolicy:
    """selector + one policy per skill (index = skill id)."""

    def __init__(
        self,
        selector: SkillSelector,
        policies: Sequence[Any],
        skill_names: Sequence[str] | None = None,
        rule: SwitchRule | None = None,
    ) -> None:
        self.selector = selector
        self.policies = list(policies)
        self.skill_names = list(skill_names or selector.skill_names)
        if len(self.policies) != selector.n_skills or len(self.skill_names) != selector.n_skills:
            raise UserError(
                f"the selector knows {selector.n_skills} skills but {len(self.policies)} skill policies "
                f"and {len(self.skill_names)} names were given"
            )
        self.switcher = SkillSwitcher(rule or selector.config.switch)
        self.reset()

    def reset(self) -> None:
        """Start of an episode: reset selector, switcher and every skill policy."""
        self.selector.reset()
        self.switcher.reset()
        for p in self.policies:
            p.reset()
        self.active: int | None = None
        self.primitive: str | None = None
        self.last_attention = None
        self.last_probs: np.ndarray | None = None
        self._sequence: list[list] = []  # [skill name, first step, steps]
        self._moves_back = 0
        self._t = 0
        self._recent: deque[Mapping[str, np.ndarray]] = deque(maxlen=HANDOVER_STEPS)

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """One env observation -> (10,) action of the active skill's policy."""
        probs = self.selector.predict(obs)
        self.last_probs = probs
        active = self.switcher.update(int(np.argmax(probs)))
        if active != self.active:
            # Flush: the new skill plans from scratch on the current observation, with the history
            # of the steps before it (the episode's first observation stands in before step 0).
            incoming = self.policies[active]
            prime = getattr(incoming, "prime", None)
            if prime is not None:
                prime(list(self._recent) or [obs])
            else:
                incoming.reset()
            self._moves_back += int(self.active is not None and active < self.active)
            self.active = active
            self._sequence.append([self.skill_names[active], self._t, 0])
        policy = self.policies[active]
        action = policy.select_action(obs)
        self.primitive = self.skill_names[active]
        self.last_attention = getattr(policy, "last_attention", None)
        self._sequence[-1][2] += 1
        self._t += 1
        self._recent.append(obs)
        return action

    @property
    def switches(self) -> int:
        return max(0, len(self._sequence) - 1)

    def episode_stats(self) -> dict:
        """Per-episode extras for the runner JSON: skill sequence (run-length), switch count, and how
        many of the switches went back to an earlier skill."""
        return {
            "skill_sequence": [name for name, _, _ in self._sequence],
            "skill_segments": [{"skill": n, "start": s, "steps": k} for n, s, k in self._sequence],
            "switches": self.switches,
            "moves_back": self._moves_back,
        }

    @classmethod
    def load(
        cls,
        directory: str | Path,
        device: str = "cpu",
        policy_loader: Callable[[Path, str], Any] | None = None,
        switch: Mapping[str, Any] | None = None,
        mask: Sequence[str] | Mapping[str, Sequence[str]] | None = None,
    ) -> HierarchicalPolicy:
        """Load a ``train-skills`` run dir (``skills.json`` + skill policy dirs + ``selector/``).

        ``policy_loader(path, device)`` defaults to ``DiffusionPolicy.load``. Each skill policy must
        use exactly the modalities the manifest records for it (the attention selection). ``switch``:
        SwitchRule fields that replace the run's own (see ``switch_rule``). ``mask``: modalities the
        skill policies run masked (``rollout --mask``; see ``skill_masks``).
        """
        root = Path(directory)
        manifest = read_manifest(root)
        masks = skill_masks(manifest, mask)
        if policy_loader is None:
            policy_loader = DiffusionPolicy.load
        selector = SkillSelector.load(root / manifest["selector"])
        policies = []
        for skill in manifest["skills"]:
            pdir = root / skill["dir"]
            if not pdir.is_dir():
                raise UserError(f"skill policy directory {pdir} is missing; re-run train-skills")
            pol = policy_loader(pdir, device)
            mods = policy_modalities(pol)
            if mods is not None and sorted(mods) != sorted(skill["modalities"]):
                raise UserError(
                    f"skill {skill['name']} in {pdir} uses modalities {mods} but {MANIFEST_FILE} "
                    f"selected {skill['modalities']}; the run dir is inconsistent"
                )
            if masks.get(skill["name"]):
                pol.set_mask(masks[skill["name"]])
            policies.append(pol)
        rule = switch_rule(root, manifest, switch)
        return cls(selector, policies, [s["name"] for s in manifest["skills"]], rule)


def skill_masks(
    manifest: Mapping[str, Any], mask: Sequence[str] | Mapping[str, Sequence[str]] | None
) -> dict[str, list[str]]:
    """{skill name: modalities it runs masked} for ``rollout --hierarchical --mask``: a list masks
    those modalities in every skill, a mapping names skills (UserError for a name not in the run)."""
    skill_names = [s["name"] for s in manifest["skills"]]
    if not mask:
        return {}
    if not isinstance(mask, Mapping):
        return {name: list(mask) for name in skill_names}
    unknown = [name for name in mask if name not in skill_names]
    if unknown:
        raise UserError(f"--mask names skills {unknown} that the run lacks; its skills are {skill_names}")
    return {name: list(mods) for name, mods in mask.items()}


def switch_rule(
    root: str | Path, manifest: Mapping[str, Any] | None = None, override: Mapping[str, Any] | None = None
) -> SwitchRule:
    """The switching rule skills run ``root`` runs with: the one it was trained with (``skills.json``;
    runs whose manifest predates it: the selector's saved config), with the fields of ``override``
    (e.g. ``rollout --switch-rule``) replaced. Reads JSON only, no weights."""
    manifest = read_manifest(root) if manifest is None else manifest
    base = manifest.get("switch")
    if base is None:
        base = (_selector_config(manifest, root) or {}).get("switch", {})
    return make_switch_rule({**base, **(override or {})})


def split_options(options: Mapping[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """A hierarchical spec's options as (sampler settings, the same for every skill policy;
    switching-rule override or None)."""
    rest = dict(options or {})
    return rest, rest.pop("switch", None)


def make_switch_rule(fields: Mapping[str, Any]) -> SwitchRule:
    """SwitchRule from a dict; an unknown field is a UserError that lists the known ones."""
    known = set(SwitchRule.__dataclass_fields__)
    unknown = sorted(set(fields) - known)
    if unknown:
        raise UserError(f"unknown switching-rule field(s) {unknown}; known: {sorted(known)}")
    try:
        return SwitchRule(**fields)
    except (TypeError, ValueError) as exc:
        raise UserError(f"switching rule {dict(fields)}: {exc}") from None


def read_manifest(root: str | Path) -> dict:
    """Read and check ``skills.json`` of a train-skills run dir."""
    path = Path(root) / MANIFEST_FILE
    if not path.is_file():
        raise UserError(f"{root} is not a train-skills run (no {MANIFEST_FILE}); run `cmaskill train-skills`")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path} is not valid JSON: {exc}") from None
    for key in ("skills", "selector"):
        if key not in manifest:
            raise UserError(f"{path} lacks {key!r}; re-run train-skills")
    if not manifest.get("complete", False):
        raise UserError(f"{root} is an unfinished train-skills run; re-run or resume it")
    return manifest


# ---- the evaluation runner's "hierarchical" kind ----------------------------------------------------
def make_hierarchical_policy(spec: Any) -> HierarchicalPolicy:
    """Runner factory (kind "hierarchical"): ``spec.path`` is a train-skills run dir."""
    rest, mask = split_mask(getattr(spec, "options", None))
    options, switch = split_options(rest)
    return HierarchicalPolicy.load(
        spec.path,
        spec_device(spec),
        lambda p, d: load_with_sampler(p, d, options),
        switch=switch,
        mask=mask,
    )


def needed_modalities(
    manifest: Mapping[str, Any], root: str | Path, masks: Mapping[str, Sequence[str]] | None = None
) -> list[str]:
    """Every observation modality the skill policies (less what ``masks`` masks per skill name) and
    the selector of run ``root`` read."""
    masks = masks or {}
    used = {m for s in manifest["skills"] for m in s["modalities"] if m not in masks.get(s["name"], ())}
    used |= set((_selector_config(manifest, root) or {}).get("features", []))
    return [m for m in names.MODALITIES if m in used]


def _selector_config(manifest: Mapping[str, Any], root: str | Path) -> dict[str, Any] | None:
    """The selector's saved config (``selector.json``) of run ``root``, None when the file is missing."""
    path = Path(root) / manifest["selector"] / "selector.json"
    return json.loads(path.read_text())["config"] if path.is_file() else None


def hierarchical_env_kwargs(spec: Any) -> dict[str, Any]:
    """Env kwargs for a skills run: each skill checkpoint's (as for a flat rollout), merged: the
    union of the cameras the skills and the selector read, one image size, tactile when any reads it."""
    root = Path(spec.path)
    manifest = read_manifest(root)
    masks = skill_masks(manifest, split_mask(getattr(spec, "options", None))[1])
    merged: dict[str, Any] = {}
    cameras: set[str] = set()
    for skill in manifest["skills"]:
        kw = checkpoint_env_kwargs(SimpleNamespace(path=str(root / skill["dir"])))
        cameras |= set(kw.pop("cameras", ()))
        size = kw.get("image_size")
        if cameras and "image_size" in merged and size is not None and size != merged["image_size"]:
            raise UserError(
                f"skills in {root} read images of different sizes ({merged['image_size']}, {size})"
            )
        tactile = merged.get("tactile", False) or kw.get("tactile", False)
        merged.update(kw)
        merged["tactile"] = bool(tactile)
    mods = needed_modalities(manifest, root, masks)
    cameras |= {m for m in mods if m in names.CAMERAS}
    if names.TACTILE in mods:
        merged["tactile"] = True
    # a camera that every skill reading it runs masked (and the selector does not read) is not rendered
    merged["cameras"] = tuple(m for m in names.CAMERAS if m in cameras and (not masks or m in mods))
    merged.pop("randomness", None)  # the rollout's --randomness decides
    return merged


def _skill_dirs(root: str | Path) -> list[Path]:
    return [Path(root) / skill["dir"] for skill in read_manifest(root)["skills"]]


def checked_masks(root: str | Path, mask: Any) -> dict[str, list[str]]:
    """``skill_masks`` of run ``root``, each checked against its skill policy's config (``check_mask``:
    modalities it uses, not all of them, trained with modality dropout), in canonical order."""
    manifest = read_manifest(root)
    out = {}
    for skill in manifest["skills"]:
        wanted = skill_masks(manifest, mask).get(skill["name"])
        if wanted:
            config = PolicyConfig.from_dict(read_policy_config(Path(root) / skill["dir"])["policy"])
            try:
                out[skill["name"]] = list(check_mask(config, wanted))
            except UserError as exc:
                raise UserError(f"--mask for skill {skill['name']}: {exc}") from None
    return out


def check_hierarchical_spec(spec: Any) -> None:
    """Runner hook (kind "hierarchical"): the spec's sampler settings fit every skill policy, its
    switching-rule fields are valid and its mask fits the skills it names (UserError)."""
    rest, mask = split_mask(spec.options)
    sampler, switch = split_options(rest)
    if sampler:
        effective_sampler(_skill_dirs(spec.path), sampler)
    if switch:
        switch_rule(spec.path, override=switch)
    if mask:
        checked_masks(spec.path, mask)


def describe_hierarchical_spec(spec: Any) -> dict[str, Any]:
    """Runner hook (kind "hierarchical"): the sampler settings (one value per setting when all skills
    agree, else the skills' list), the switching rule that ran and the modalities each skill ran
    masked (``--mask``), for the result."""
    rest, mask = split_mask(spec.options)
    sampler, switch = split_options(rest)
    out = {
        "sampler": effective_sampler(_skill_dirs(spec.path), sampler),
        "switch": switch_rule(spec.path, override=switch).to_dict(),
    }
    if mask:
        out["mask"] = checked_masks(spec.path, mask)
    return out


def hierarchical_training_seeds(spec: Any) -> set[int] | None:
    """Runner hook (kind "hierarchical"): the training demos' env seeds, which its first skill's
    checkpoint knows (None when unknown)."""
    skill_dirs = sorted(Path(spec.path).glob("skill_*"))
    if not skill_dirs:
        return None
    try:
        return training_seeds(skill_dirs[0])
    except UserError:
        return None
