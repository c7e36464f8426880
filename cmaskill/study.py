"""`cmaskill reproduce`: the paper's study end to end, with a report people can read.

collect -> train (whole-trajectory baseline) -> attend -> segment -> train-skills (expert labels, then
unsupervised labels) -> rollout (flat, hierarchical x 2) -> report.md + report.html.

Each stage records its outputs and summary in ``<out>/study.json`` when it finishes; ``--resume`` skips
finished stages and lets an interrupted one continue from its own resume mechanism (collect, train and
train-skills each resume). Budgets: ``smoke`` (minutes, CI), ``cpu`` (default, hours on a 2-core
laptop), ``paper`` (the paper's sizes and 1.2 M steps, for a GPU machine).
"""

from __future__ import annotations

import html
import json
import platform
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cmaskill.errors import UserError
from cmaskill_sim import names

STATE_FILE = "study.json"

# Tiny networks for the smoke budget (same structure, fewer channels).
_SMOKE_POLICY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}


@dataclass(frozen=True)
class StudyBudget:
    """Sizes of one study budget (every stage reads its settings from here)."""

    demos: int  # expert demos collected
    image_size: int  # camera side (px)
    preset: str  # `cmaskill train` preset
    train_steps: int | None  # baseline steps (None = the preset's); skills share the same total
    policy: dict[str, Any] = field(default_factory=dict)  # PolicyConfig overrides
    train_options: dict[str, Any] = field(default_factory=dict)  # further TrainConfig fields (all runs)
    rollout_workers: int | None = None  # None = the study's --workers
    batch_size: int | None = None  # None = the preset's
    episodes: int = 50  # rollout episodes per policy
    rollout_max_steps: int | None = None  # None = the env's 700
    tsne_points: int = 1500
    selector_epochs: int = 30
    select_ks: tuple[int, ...] = tuple(range(2, 13))


BUDGETS: dict[str, StudyBudget] = {
    # CI-sized: every stage runs, numbers mean nothing.
    "smoke": StudyBudget(
        demos=4,
        image_size=32,
        preset="cpu",
        train_steps=30,
        policy=_SMOKE_POLICY,
        # checkpoints part-way (not only at the end), so that a resumed smoke study resumes mid-run
        train_options={"val_items": 16, "mse_items": 4, "eval_every": 0, "checkpoint_every": 3},
        rollout_workers=1,  # two 40-step episodes: a worker pool's start-up would cost more than them
        batch_size=8,
        episodes=2,
        rollout_max_steps=40,
        tsne_points=0,
        selector_epochs=2,
        select_ks=(2, 3, 4),
    ),
    # The default: the `cpu` preset's model and budget on 50 demos (hours on a 2-core laptop).
    "cpu": StudyBudget(demos=50, image_size=96, preset="cpu", train_steps=None),
    # The paper's sizes: U-Net 256/512/1024, batch 32, 1.2 M steps (weeks on a CPU; use a GPU).
    "paper": StudyBudget(demos=50, image_size=96, preset="paper", train_steps=None),
}


@dataclass
class StudyConfig:
    """Settings of one `cmaskill reproduce` run."""

    budget: str = "cpu"  # a key of BUDGETS
    out: str = "study"
    resume: bool = False
    seed: int = 0  # collect seed; rollouts use unseen seeds above the collect range
    workers: int | str = "auto"  # collect/rollout worker processes
    device: str = "auto"  # torch device for training
    randomness: str = "low"
    source: str = "expert"  # collect's episode source ("fake" = random arrays, for tests of the plumbing)

    def __post_init__(self) -> None:
        if self.budget not in BUDGETS:
            raise UserError(f"budget {self.budget!r} is unknown; choose one of {', '.join(BUDGETS)}")
        if self.randomness not in names.RANDOMNESS_LEVELS:
            raise UserError(
                f"randomness must be one of {', '.join(names.RANDOMNESS_LEVELS)}, got {self.randomness!r}"
            )

    @property
    def sizes(self) -> StudyBudget:
        return BUDGETS[self.budget]

    def resolved_workers(self) -> int:
        import os

        return (os.cpu_count() or 1) if self.workers == "auto" else int(self.workers)


@dataclass
class Study:
    """Paths of one study folder and its record of finished stages."""

    config: StudyConfig
    root: Path
    state: dict[str, Any]

    @property
    def data(self) -> Path:
        return self.root / "data" / "one_leg.h5"

    @property
    def baseline(self) -> Path:
        return self.root / "runs" / "baseline"

    @property
    def attention(self) -> Path:
        return self.root / "analysis" / "attention.h5"

    @property
    def segments(self) -> Path:
        return self.root / "analysis" / "segments.h5"

    def skills(self, labels: str) -> Path:
        return self.root / "runs" / f"skills_{labels}"

    def rollout_json(self, name: str) -> Path:
        return self.root / "rollouts" / f"{name}.json"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    def save(self) -> None:
        tmp = self.root / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(self.state, indent=2, default=str))
        tmp.replace(self.root / STATE_FILE)


# ---- stages ---------------------------------------------------------------------------------------
def _collect(s: Study) -> dict[str, Any]:
    from cmaskill.data.collect import CollectConfig, collect

    b = s.config.sizes
    s.data.parent.mkdir(parents=True, exist_ok=True)
    summary = collect(
        CollectConfig(
            n=b.demos,
            out=str(s.data),
            seed=s.config.seed,
            randomness=s.config.randomness,
            workers=s.config.workers,
            image_size=b.image_size,
            resume=s.data.exists(),
            source=s.config.source,
        )
    )
    if not summary["complete"]:
        raise UserError(
            f"collect stopped with {summary['successful_demos']}/{b.demos} demos; re-run with --resume"
        )
    return summary


def _train_config(s: Study, out: Path, **kw: Any) -> Any:
    from cmaskill.train import TrainConfig

    b = s.config.sizes
    return TrainConfig(
        data=str(s.data),
        modalities="all",
        preset=b.preset,
        steps=b.train_steps,
        batch_size=b.batch_size,
        device=s.config.device,
        seed=s.config.seed,
        out=str(out),
        resume=out.exists(),
        policy=dict(b.policy),
        **{**b.train_options, **kw},
    )


def _train(s: Study) -> dict[str, Any]:
    from cmaskill.train import train

    return train(_train_config(s, s.baseline)).to_dict()


def _attend(s: Study) -> dict[str, Any]:
    from cmaskill.attention import AttendConfig, run_attend

    res = run_attend(
        AttendConfig(
            policy=str(s.baseline),
            data=str(s.data),
            demos="all",
            out=str(s.attention),
            figures=str(s.figures / "attention"),
        )
    )
    return res.to_dict()


def _segment(s: Study) -> dict[str, Any]:
    from cmaskill.segment.run import SegmentConfig, segment

    b = s.config.sizes
    res = segment(
        SegmentConfig(
            attention=str(s.attention),
            k=len(names.PRIMITIVES),
            out=str(s.segments),
            figures=str(s.figures / "segment"),
            data=str(s.data),
            tsne_points=b.tsne_points,
            select_ks=b.select_ks,
        )
    )
    return {k: v for k, v in asdict(res).items() if k != "rows"} | {"rows": res.rows}


def _train_skills(labels: str) -> Callable[[Study], dict[str, Any]]:
    def stage(s: Study) -> dict[str, Any]:
        from cmaskill.skills.selector import SelectorConfig
        from cmaskill.skills.train_skills import TrainSkillsConfig, train_skills

        b = s.config.sizes
        out = s.skills(labels)
        return train_skills(
            TrainSkillsConfig(
                data=str(s.data),
                labels="expert" if labels == "expert" else str(s.segments),
                total_steps=None,  # = the baseline's steps: equal total budget, as the paper
                modalities="attention",
                attention=str(s.attention),
                baseline=str(s.baseline),
                out=str(out),
                preset=b.preset,
                batch_size=b.batch_size,
                device=s.config.device,
                seed=s.config.seed,
                train_options={**b.train_options, **({"policy": dict(b.policy)} if b.policy else {})},
                selector=SelectorConfig(epochs=b.selector_epochs),
                resume=out.exists(),
            )
        )

    return stage


def _rollout(name: str) -> Callable[[Study], dict[str, Any]]:
    def stage(s: Study) -> dict[str, Any]:
        from cmaskill.rollout import PolicySpec, RolloutConfig, run_rollout

        b = s.config.sizes
        if name == "flat":
            spec = PolicySpec(kind="checkpoint", path=str(s.baseline))
        else:
            spec = PolicySpec(kind="hierarchical", path=str(s.skills(name.removeprefix("hierarchical_"))))
        path = s.rollout_json(name)
        # the runner `cmaskill rollout` uses: same JSON, and the check against the demos' seeds
        result = run_rollout(
            RolloutConfig(
                policy=spec,
                episodes=b.episodes,
                seed=_unseen_seed(s.config),
                randomness=s.config.randomness,
                workers=min(b.rollout_workers or s.config.resolved_workers(), b.episodes),
                json_path=str(path),
                env_options={} if b.rollout_max_steps is None else {"max_steps": b.rollout_max_steps},
            )
        )
        return {k: v for k, v in result.items() if k != "per_episode"}

    return stage


STAGES: tuple[tuple[str, Callable[[Study], dict[str, Any]]], ...] = (
    ("collect", _collect),
    ("train", _train),
    ("attend", _attend),
    ("segment", _segment),
    ("train_skills_expert", _train_skills("expert")),
    ("train_skills_unsupervised", _train_skills("unsupervised")),
    ("rollout_flat", _rollout("flat")),
    ("rollout_hierarchical_expert", _rollout("hierarchical_expert")),
    ("rollout_hierarchical_unsupervised", _rollout("hierarchical_unsupervised")),
)


def _versions() -> dict[str, str]:
    import numpy
    import pybullet
    import torch

    import cmaskill

    commit = "unknown"
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).parent,
                timeout=5,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "cmaskill": cmaskill.__version__,
        "commit": commit,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "pybullet_api": str(pybullet.getAPIVersion()),
        "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
    }


def _finished_output_present(study: Study, name: str) -> bool:
    """Whether train or train-skills already has a complete output (collect tells by its summary)."""
    if name == "train":
        from cmaskill.train import finished_run

        steps = int(_train_config(study, study.baseline).resolved("steps"))
        return finished_run(study.baseline, steps) is not None
    if name.startswith("train_skills_"):
        from cmaskill.skills.hierarchical import read_manifest

        try:
            read_manifest(study.skills(name.removeprefix("train_skills_")))  # raises unless complete
        except UserError:
            return False
        return True
    return False  # attend, segment and rollouts always run


def _output_wall_s(name: str, summary: dict[str, Any]) -> float | None:
    """Wall time recorded by a training output itself (train: its final run; skills: the skills' runs
    summed), shown for a stage that reused it."""
    if name == "train":
        return summary.get("wall_s")
    if name.startswith("train_skills_"):
        walls = [r.get("wall_s") for r in summary.get("skill_results", [])]
        return round(sum(walls), 2) if walls and None not in walls else None
    return None


def reproduce(config: StudyConfig, progress: bool = True) -> Path:
    """Run (or resume) the whole study in ``config.out``; returns the path of ``report.md``."""
    root = Path(config.out)
    state_path = root / STATE_FILE
    if state_path.exists():
        if not config.resume:
            raise UserError(
                f"{root} already holds a study; pass --resume to continue it, or choose another --out"
            )
        state = json.loads(state_path.read_text())
        if state.get("budget") != config.budget:
            raise UserError(
                f"{root} holds a {state.get('budget')!r} study, not {config.budget!r}; use another --out"
            )
    elif root.exists() and any(root.iterdir()) and not config.resume:
        raise UserError(f"{root} exists and is not empty; choose another --out (or --resume a study there)")
    else:
        state = {"budget": config.budget, "config": asdict(config), "stages": {}}
    root.mkdir(parents=True, exist_ok=True)
    study = Study(config, root, state)
    state["budget_sizes"] = asdict(config.sizes)
    state["versions"] = _versions()
    study.save()
    for name, run in STAGES:
        if name in state["stages"]:
            if progress:
                print(f"[reproduce] {name}: done earlier, skipped")
            continue
        if progress:
            print(f"[reproduce] {name} ...", flush=True)
        reused = _finished_output_present(study, name)
        t0 = time.perf_counter()
        summary = run(study)
        state["stages"][name] = {
            "wall_s": round(time.perf_counter() - t0, 2),
            "commit": state["versions"]["commit"],
            "finished": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            # a stage that found its output complete (an earlier run, or one copied in) only re-read it:
            # its wall time here is not the work's; the output's own record is kept beside it
            "reused_output": reused or (name == "collect" and summary.get("new_attempts") == 0),
            "output_wall_s": _output_wall_s(name, summary),
            "summary": summary,
        }
        study.save()
        if progress:
            print(f"[reproduce] {name}: {state['stages'][name]['wall_s']:.1f} s", flush=True)
    report = write_report(study)
    if progress:
        print(f"[reproduce] report: {report} (and {report.with_suffix('.html')})")
    return report


def _unseen_seed(config: StudyConfig) -> int:
    from cmaskill.rollout import UNSEEN_SEED_BASE

    return UNSEEN_SEED_BASE + config.seed


# ---- report ---------------------------------------------------------------------------------------
# A report is a list of blocks rendered to both Markdown and HTML: ("h", level, text), ("p", text),
# ("table", header, rows), ("img", path relative to the study folder, caption), ("md", markdown file).
Block = tuple


def _table(header: list[str], rows: list[list[Any]]) -> Block:
    return ("table", header, [[_fmt(v) for v in r] for r in rows])


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.3f}".rstrip("0").rstrip(".")
    return str(v)


def _rel(study: Study, path: str | Path | None) -> str | None:
    if not path:
        return None
    p = Path(path)
    if not p.is_absolute():
        p = Path.cwd() / p
    try:
        return str(p.resolve().relative_to(study.root.resolve()))
    except ValueError:
        return str(p)


def _md_table_file(path: str | Path | None) -> Block | None:
    """A Markdown file a tool wrote, its headings pushed two levels down to nest under the report's."""
    if path and Path(path).is_file():
        lines = Path(path).read_text().strip().splitlines()
        return ("md", "\n".join("##" + ln if ln.startswith("#") else ln for ln in lines))
    return None


def _report_blocks(study: Study) -> list[Block]:
    st = study.state["stages"]
    b = study.config.sizes
    blocks: list[Block] = [
        ("h", 1, "cmaskill study: modality selection and skill segmentation via CMA"),
        (
            "p",
            f"Budget **{study.config.budget}** ({b.demos} demos at {b.image_size} px, `{b.preset}` preset, "
            f"baseline steps {st.get('train', {}).get('summary', {}).get('steps', 'n/a')}, "
            f"{b.episodes} rollout episodes per policy at `{study.config.randomness}` randomness). "
            + (
                "Smoke budget: every stage runs, the numbers are not meaningful."
                if study.config.budget == "smoke"
                else ""
            ),
        ),
    ]
    c = study.config
    attempts = st.get("collect", {}).get("summary", {}).get("attempts", b.demos)
    rolls = [v["summary"] for k, v in st.items() if k.startswith("rollout_")]
    overlap = sorted({x for r in rolls for x in r.get("seed_overlap", [])})
    checked = bool(rolls) and all("seed_overlap" in r for r in rolls)  # older studies did not check
    blocks.append(
        (
            "p",
            f"Seeds: collect env seeds {c.seed}-{c.seed + attempts - 1}; training seed {c.seed}; "
            f"rollout env seeds {_unseen_seed(c)}-{_unseen_seed(c) + b.episodes - 1}"
            + (f" (seeds that were also demos': {overlap or 'none'})." if checked else "."),
        )
    )
    # stages, wall time, provenance, versions
    rows = []
    for name in [n for n, _ in STAGES if n in st]:  # pipeline order, also for stages redone later
        v = st[name]
        note = ""
        if v.get("reused_output"):
            own = v.get("output_wall_s")
            note = "output found complete and reused" + (f"; its own run took {own:.0f} s" if own else "")
        rows.append(
            [name, v["wall_s"], v.get("commit", "not recorded"), v.get("finished", "not recorded"), note]
        )
    blocks += [
        ("h", 2, "Stages"),
        _table(["stage", "wall time (s)", "commit", "finished", "note"], rows),
    ]
    ver = study.state.get("versions", {})
    blocks.append(("p", "Versions: " + ", ".join(f"{k} {v}" for k, v in ver.items())))

    if "collect" in st:
        c = st["collect"]["summary"]
        blocks += [
            ("h", 2, "Expert demonstrations"),
            _table(
                ["demos", "attempts", "expert success", "file size (MB)", "wall (s)"],
                [
                    [
                        c.get("successful_demos"),
                        c.get("attempts"),
                        f"{100 * c.get('successful_demos', 0) / max(1, c.get('attempts', 1)):.0f} %",
                        round(c.get("file_bytes", 0) / 1e6, 1),
                        c.get("wall_s") if c.get("new_demos") else "file found complete",
                    ]
                ],
            ),
        ]
    if "train" in st:
        t = st["train"]["summary"]
        blocks += [
            ("h", 2, "Whole-trajectory policy (baseline)"),
            _table(
                ["preset", "steps", "train loss", "valid loss", "action MSE", "steps/s", "wall (min)"],
                [
                    [
                        t["preset"],
                        t["steps"],
                        t["train_loss"],
                        t["val_loss"],
                        t["action_mse"],
                        t["steps_per_s"],
                        round(t["wall_s"] / 60, 1) if t.get("wall_s") else "n/a",
                    ]
                ],
            ),
        ]
        png = study.baseline / "loss.png"
        if png.is_file():
            blocks.append(("img", _rel(study, png), "training and validation loss"))
    if "attend" in st:
        a = st["attend"]["summary"]
        cls = a.get("classification", {})
        blocks += [
            ("h", 2, "Where the policy looks (last-layer CMA attention, head-averaged)"),
            (
                "p",
                "Accuracy of predicting the primitive from the attention matrix alone (cross-validated, "
                f"grouped by demo): {_fmt(cls.get('accuracy_attention', float('nan')))}; from the 4 "
                f"per-modality weights: {_fmt(cls.get('accuracy_modality_importance', float('nan')))}; "
                f"majority chance {_fmt(cls.get('chance_majority', float('nan')))}; shuffled labels "
                f"{_fmt(cls.get('accuracy_shuffled_labels', float('nan')))}.",
            ),
        ]
        files = a.get("files", {})
        if (blk := _md_table_file(files.get("table_md"))) is not None:
            blocks.append(blk)
        if files.get("bar_chart"):
            blocks.append(
                ("img", _rel(study, files["bar_chart"]), "mean attention per modality per primitive")
            )
        heat = sorted(k for k in files if k.startswith("heatmap_"))
        if heat:
            blocks.append(("img", _rel(study, files[heat[0]]), f"attention over time ({heat[0][8:]})"))
    if "segment" in st:
        g = st["segment"]["summary"]
        files = g.get("files", {})
        blocks.append(("h", 2, "Unsupervised skill segmentation (k = 6)"))
        if (blk := _md_table_file(files.get("table_md"))) is not None:
            blocks.append(blk)
        if files.get("tsne"):
            blocks.append(("img", _rel(study, files["tsne"]), "t-SNE of CMA embeddings"))
        if files.get("ribbons"):
            blocks.append(("img", _rel(study, files["ribbons"]), "found segments vs expert labels"))
    for labels in ("expert", "unsupervised"):
        key = f"train_skills_{labels}"
        if key not in st:
            continue
        out = study.skills(labels)
        blocks.append(("h", 2, f"Skill policies vs whole trajectory ({labels} labels, equal total budget)"))
        if (blk := _md_table_file(out / "comparison.md")) is not None:
            blocks.append(blk)
        if (out / "comparison.png").is_file():
            blocks.append(("img", _rel(study, out / "comparison.png"), "validation loss per primitive"))
        man = st[key]["summary"]
        sel_rows = [[sk["name"], ",".join(sk["modalities"])] for sk in man.get("skills", [])]
        blocks.append(_table(["skill", "modalities (attention-selected)"], sel_rows))
        sm = man.get("selector_metrics", {})
        blocks.append(
            (
                "p",
                f"Skill selector: validation accuracy {_fmt(sm.get('valid_accuracy', float('nan')))} "
                f"(after switching rule {_fmt(sm.get('valid_accuracy_switched', float('nan')))}, "
                f"chance {_fmt(sm.get('chance_accuracy', float('nan')))}).",
            )
        )
    roll = [k for k in st if k.startswith("rollout_")]
    if roll:
        blocks.append(("h", 2, "Closed-loop success (unseen seeds)"))
        rows = []
        for k in roll:
            r = st[k]["summary"]
            lo, hi = r["success_ci95"]
            stages = ", ".join(f"{n} {c}" for n, c in r["stage_reached"].items() if c)
            rows.append(
                [
                    k.removeprefix("rollout_"),
                    f"{r['successes']}/{r['episodes']}",
                    f"{100 * r['success_rate']:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})",
                    stages,
                    r.get("policy_ms_per_step", "n/a"),
                    r.get("episodes_per_min", "n/a"),
                ]
            )
        header = [
            "policy",
            "successes",
            "success (95 % CI)",
            "furthest stage reached",
            "policy ms/step",
            "episodes/min",
        ]
        blocks.append(_table(header, rows))
        blocks.append(
            ("p", "Per-episode results (seeds, stages, skill sequences, switches): `rollouts/*.json`.")
        )
    return blocks


def _render_md(blocks: list[Block]) -> str:
    out: list[str] = []
    for blk in blocks:
        kind = blk[0]
        if kind == "h":
            out.append("#" * blk[1] + " " + blk[2])
        elif kind == "p":
            out.append(blk[1])
        elif kind == "table":
            header, rows = blk[1], blk[2]
            out.append("| " + " | ".join(header) + " |")
            out.append("|" + "---|" * len(header))
            out += ["| " + " | ".join(r) + " |" for r in rows]
        elif kind == "img":
            out.append(f"![{blk[2]}]({blk[1]})")
        elif kind == "md":
            out.append(blk[1])
        out.append("")
    return "\n".join(out)


def _md_table_to_html(text: str) -> str:
    """The Markdown tables the tools write (pipes) and plain lines, as HTML."""
    parts, rows = [], []

    def flush() -> None:
        if rows:
            head, body = rows[0], [r for r in rows[1:] if not set("".join(r)) <= set("-: ")]
            parts.append(
                "<table><tr>"
                + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                + "</table>"
            )
            rows.clear()

    for line in text.splitlines():
        if line.strip().startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif line.startswith("#"):
            flush()
            level = min(6, len(line) - len(line.lstrip("#")))
            parts.append(f"<h{level}>{html.escape(line.lstrip('#').strip())}</h{level}>")
        else:
            flush()
            if line.strip():
                parts.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(parts)


def _render_html(blocks: list[Block], title: str) -> str:
    body: list[str] = []
    for blk in blocks:
        kind = blk[0]
        if kind == "h":
            body.append(f"<h{blk[1]}>{html.escape(blk[2])}</h{blk[1]}>")
        elif kind == "p":
            body.append(f"<p>{html.escape(blk[1]).replace('**', '')}</p>")
        elif kind == "table":
            body.append(_md_table_to_html(_render_md([blk])))
        elif kind == "img":
            body.append(
                f'<figure><img src="{html.escape(blk[1])}" alt=""><figcaption>{html.escape(blk[2])}</figcaption></figure>'
            )
        elif kind == "md":
            body.append(_md_table_to_html(blk[1]))
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;font-size:90%}"
        "img{max-width:100%}figcaption{color:#555;font-size:90%}"
    )
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
    )


def write_report(study: Study) -> Path:
    """Write ``report.md`` and ``report.html`` in the study folder from what the stages recorded."""
    blocks = _report_blocks(study)
    md = study.root / "report.md"
    md.write_text(_render_md(blocks))
    md.with_suffix(".html").write_text(_render_html(blocks, "cmaskill study"))
    return md


def copy_report(study_dir: str | Path, dest: str | Path) -> Path:
    """Copy a study's report and the figures it shows into ``dest`` (e.g. docs/study-cpu for the repo)."""
    src, dst = Path(study_dir), Path(dest)
    dst.mkdir(parents=True, exist_ok=True)
    text = (src / "report.md").read_text()
    for line in text.splitlines():
        if line.startswith("![") and "](" in line:
            rel = line.split("](", 1)[1].rstrip(")")
            if (src / rel).is_file():
                (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / rel, dst / rel)
    for name in ("report.md", "report.html", STATE_FILE):
        shutil.copy2(src / name, dst / name)
    return dst / "report.md"
