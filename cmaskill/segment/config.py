"""Settings of ``cmaskill segment`` (light: no scikit-learn import, so the CLI builds its options from
these fields at start-up)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

from cmaskill.errors import UserError
from cmaskill.options import helped

# Feature sets: name -> attention-file fields concatenated as separately weighted blocks.
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "embedding": ("embedding",),
    "attention": ("attention",),
    "both": ("embedding", "attention"),
    "proprio": ("proprio",),
}
BASELINE_FEATURES = "proprio"  # raw proprioception: the baseline the CMA features must beat
DEFAULT_PCA_DIM = 32  # PCA dimensions kept per feature block
# the methods cmaskill.segment.methods registers, in its order (a test keeps the two equal)
METHOD_NAMES: tuple[str, ...] = ("kmeans", "tw_kmeans", "temporal", "changepoint", "ordered", "hmm")


def parse_list(value: str, valid: Sequence[str], what: str) -> list[str]:
    """``value`` ("all" or a comma list) as the names it picks from ``valid`` (UserError otherwise)."""
    if value == "all":
        return list(valid)
    items = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in items if v not in valid]
    if bad or not items:
        raise UserError(f"unknown {what} {bad or value!r}; valid: {', '.join(valid)} or 'all'")
    return items


@dataclass
class SegmentConfig:
    """Settings of one ``cmaskill segment`` run (JSON-able)."""

    attention: str = helped("attention.h5", help="Attention file from `cmaskill attend`.")
    k: int = helped(6, help="Number of skills to find.")
    features: str = helped("all", help="embedding, attention, both, proprio, a comma list, or all.")
    method: str = helped(
        "all", help="kmeans, tw_kmeans, temporal, changepoint, ordered, hmm, a comma list, or all."
    )
    out: str = helped("segments.h5", help="Segment-label file for the best method (train-skills --labels).")
    figures: str | None = helped(
        None, help="Folder for tables and figures (default: <out folder>/segment_report)."
    )
    data: str | None = helped(
        None, help="Demo file to check the attention file against (refused if another)."
    )
    pca_dim: int = DEFAULT_PCA_DIM
    seed: int = helped(0, help="Seed of k-means, PCA and t-SNE.")
    select_ks: tuple[int, ...] = tuple(range(2, 13))  # k values tried by model selection ([] = skip)
    split_ks: tuple[int, ...] = (7, 8)  # k values for the Screw split analysis (frame-wise k-means)
    tolerance: int = 5  # boundary precision/recall tolerance, steps
    # its cost grows about linearly with the points
    tsne_points: int = helped(1500, help="Frames subsampled for the t-SNE figure (0: no t-SNE).")
    tsne_iter: int = 500  # t-SNE iterations (>= 250, of which the first 250 are early exaggeration)
    # BLAS/OpenMP threads for scikit-learn/numpy. 1 by default: every call here is small (k-means on
    # <= 20k x 32), where more threads only add synchronisation cost on a loaded machine.
    threads: int | None = 1

    def __post_init__(self) -> None:
        if not isinstance(self.k, int) or self.k < 2:
            raise UserError(f"k={self.k!r} is invalid: need at least 2 segments (e.g. --k 6)")
        self.feature_list = parse_list(self.features, list(FEATURE_SETS), "feature set")
        self.method_list = parse_list(self.method, list(METHOD_NAMES), "segmentation method")
        if self.pca_dim < 1:
            raise UserError(f"pca_dim={self.pca_dim} must be >= 1")
        if self.tolerance < 0:
            raise UserError(f"tolerance={self.tolerance} must be >= 0")
        if self.tsne_points < 0:
            raise UserError(f"tsne_points={self.tsne_points} must be >= 0")
        if self.tsne_iter < 250:
            raise UserError(f"tsne_iter={self.tsne_iter} must be >= 250 (scikit-learn's minimum)")
        self.select_ks = tuple(int(k) for k in self.select_ks)
        self.split_ks = tuple(int(k) for k in self.split_ks)

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        return {k: v for k, v in d.items() if k not in ("feature_list", "method_list")}
