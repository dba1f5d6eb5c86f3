"""A learned instance segmenter of heightmaps, trained only on simulated scenes.

The network (:class:`~unveiler.nn.unet.UNet`, about 0.4 M parameters) reads six channels per
heightmap cell and predicts two maps:

- input: height / ``height_scale`` (clipped to [0, 3]), whether the cell was observed, whether
  colour is given, and the colour's R, G, B in [-0.5, 0.5] (0 where unobserved or absent);
- output: ``foreground`` (an object is seen in this cell) and ``boundary`` (the cell lies on
  a contact between two objects: within one cell of a cell of another object), and, in a
  network configured with ``seed_head``, ``core`` (the cell is in its object's core: at least
  two cells from any other object's or the table's cells, or, for an object nowhere that
  wide, as far from them as its cells get), and, in one configured with ``vote_head``, three
  unbounded maps: each cell's *vote* for its object's centre (:func:`vote_centres`).

Instances come out of them as in boundary-aware nuclei segmentation (e.g. DCAN, Chen et al.
2016): the foreground cells away from any boundary are seeds, each 4-connected group of seeds
one object; a flood ordered by the boundary probability (:func:`grow_seeds`) grows the seeds
over the rest of the foreground, so two objects meet where a boundary is most certain; objects
under ``min_area_px`` cells are dropped. Seed groups under ``min_seed_px`` cells are more often
pieces of an object cut off by a doubtful stretch of boundary than objects, but a small or
mostly hidden object shows no more: a group of ``small_seed_px`` cells or more stays an object
when the network is sure of the contact between it and everything it touches (the "contact"
rule of :func:`instances_from_maps`, on by default). Colour matters where heights meet flush
(two boxes of one height side by side), depth where colour misleads (a printed texture, a
shadow): the training data randomises both (:mod:`unveiler.sim.segmentation_data`).

A thin piece of an object (the sliver of one that others lie on, seen between them) lies within
one cell of a contact everywhere: the boundary leaves it no seed, and it is grown into a
neighbour. The core head gives every object a seed, thin ones too: with it, the seeds are the
core's groups of at least ``min_core_px`` cells instead. On held-out views it did not segment
better than the boundary seeds (``reports/perception/held-out/core-head.md``), so the shipped
weights have no core head.

An object the boundary splits (a bottle's neck and body, a mug's handle, a toy's lumps: shapes
whose valleys and steps look like contacts) is still one object to its cells' votes. As in
UOIS-Net (Xie et al. 2020), which groups unseen objects by the 3D centres their pixels vote
for, a vote head predicts for every foreground cell the offset to its object's centre: across
(rows and columns, in cells) and in height (the mean height of the object's cells in the
segmenter's input, metres; sampling gaps filled as :func:`~unveiler.perception.segmentation.segmentation_input`
fills them). Two
touching pieces whose votes agree in all three are merged (:func:`merge_agreeing_votes`). The
height keeps apart an object lying centred on another, whose visible ring votes for the same
point across but lower down. The shipped weights (segmenter-6) have a vote head. Merging at 5
cells and 2 cm raised precision on unseen household objects and cost recall on small compact
ones; bounded by half the larger piece's radius too (the default), it keeps most of the
compact recall and less of the household gain (``reports/perception/README.md``, "segmenter-6").

Cells that no camera saw (``unknown``) are never part of a mask.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from unveiler.nn.checkpoints import CheckpointError, checkpoint_path, load_for_inference, read_metadata, seeded_network
from unveiler.nn.unet import UNet
from unveiler.perception.camera import PerceptionError

KIND = "segmenter"
SHIPPED_WEIGHTS = "segmenter-unet.safetensors"
IN_CHANNELS = 6
OUTPUTS = ("foreground", "boundary")
CORE_OUTPUT = "core"
VOTE_OUTPUTS = ("vote_row", "vote_col", "vote_height")
"""The vote head's maps, after the probabilities: offsets to the object's centre in rows and
columns (cells / :data:`VOTE_SCALE_PX`) and in height (metres / ``height_scale``)."""
VOTE_SCALE_PX = 20.0
"""Cells of lateral offset that the vote head's row and column maps give as 1 (the network's
outputs stay of order one for objects up to 20 cm across at 5 mm cells)."""


@dataclass(frozen=True)
class SegmenterNetConfig:
    """The network's shape and input scaling (stored in its checkpoints).

    Attributes:
        name: a label for the configuration.
        widths: U-Net channels per level, full resolution first.
        height_scale: metres that map to 1 in the height channel.
    """

    name: str = field(default="small", metadata={"help": "a label for the network configuration"})
    widths: tuple[int, ...] = field(default=(16, 32, 64, 96), metadata={"help": "U-Net channels per level, full resolution first"})
    height_scale: float = field(default=0.10, metadata={"help": "metres that map to 1 in the height channel"})
    seed_head: bool = field(default=False, metadata={"help": "a third output: each object's core, seeds for thin pieces (module docstring)"})
    vote_head: bool = field(
        default=False, metadata={"help": "three more outputs: each cell's vote for its object's centre, to merge split pieces (module docstring)"}
    )

    @property
    def outputs(self) -> tuple[str, ...]:
        """The network's probability maps, in channel order (the vote maps follow them)."""
        return (*OUTPUTS, CORE_OUTPUT) if self.seed_head else OUTPUTS

    @property
    def vote_scale(self) -> np.ndarray:
        """(3, 1, 1) float32: what one unit of each vote map is, in cells, cells and metres."""
        return np.array([VOTE_SCALE_PX, VOTE_SCALE_PX, self.height_scale], np.float32)[:, None, None]

    @property
    def channels(self) -> int:
        """The network's output channels: the probabilities, then the votes."""
        return len(self.outputs) + (len(VOTE_OUTPUTS) if self.vote_head else 0)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["widths"] = list(self.widths)
        return data


def build_network(config: SegmenterNetConfig) -> UNet:
    return UNet(IN_CHANNELS, config.channels, tuple(config.widths))


def network_inputs(heightmap: np.ndarray, color: np.ndarray | None, observed: np.ndarray, height_scale: float) -> np.ndarray:
    """(IN_CHANNELS, H, W) float32 input of one heightmap (module docstring).

    Args:
        heightmap: (H, W) metres above the table.
        color: (H, W, 3) uint8 RGB or None.
        observed: (H, W) bool, cells some depth point fell into.
        height_scale: metres per unit of the height channel.
    """
    heights = np.clip(np.asarray(heightmap, np.float32) / height_scale, 0.0, 3.0) * observed
    planes = [heights, observed.astype(np.float32)]
    if color is None:
        planes += [np.zeros_like(heights)] * 4
    else:
        rgb = (np.asarray(color, np.float32) / 255.0 - 0.5) * observed[..., None]
        planes += [np.ones_like(heights), rgb[..., 0], rgb[..., 1], rgb[..., 2]]
    return np.stack(planes).astype(np.float32)


GROWTH_LEVELS = (0.6, 0.7, 0.8, 0.9, 1.01)
"""Boundary probabilities the seeds grow through, in this order (:func:`grow_seeds`)."""


def grow_seeds(seeds: np.ndarray, foreground: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """(H, W) int32 labels: the seed labels ((H, W), 0 = none) grown over the foreground,
    through the cells of lowest boundary probability first. A flood ordered by value like a
    watershed's, written here because OpenCV's watershed orders its flood by the difference
    between neighbours and lets a background marker take foreground cells (a wide contact band
    of one probability went to the background), and scikit-image is not a dependency: at each
    level of :data:`GROWTH_LEVELS` every object grows one cell at a time (3 x 3 dilation) into
    the unassigned foreground cells below that level until none is left it can reach. Where two
    objects reach one cell in the same step, the higher label takes it."""
    labels = seeds.astype(np.int32).copy()
    kernel = np.ones((3, 3), np.uint8)
    for level in GROWTH_LEVELS:
        allowed = foreground & (boundary < level)
        while True:
            open_cells = allowed & (labels == 0)
            if not open_cells.any():
                break
            grown = cv2.dilate(labels.astype(np.float32), kernel).astype(np.int32)
            new = open_cells & (grown > 0)
            if not new.any():
                break
            labels[new] = grown[new]
    return labels


def border_means(labels: np.ndarray, boundary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The borders between the objects of an (H, W) label map (0 = none): (P, 2) int pairs
    (lower label, higher label) of the objects that 4-touch, and (P,) the mean ``boundary``
    probability ((H, W)) over their shared border (the cells of either that 4-touch the
    other). Both are empty when no two objects touch."""
    pairs, values = [], []
    for a, b, pa, pb in ((labels[:, :-1], labels[:, 1:], boundary[:, :-1], boundary[:, 1:]), (labels[:-1], labels[1:], boundary[:-1], boundary[1:])):
        touching = (a > 0) & (b > 0) & (a != b)
        lo, hi = np.minimum(a, b)[touching], np.maximum(a, b)[touching]
        pairs += [np.stack([lo, hi], 1)] * 2
        values += [pa[touching], pb[touching]]
    weights = np.concatenate(values)
    if not len(weights):
        return np.zeros((0, 2), np.int64), np.zeros(0)
    keys, inverse = np.unique(np.concatenate(pairs), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    means: np.ndarray = np.bincount(inverse, weights=weights) / np.bincount(inverse)
    return keys, means


def merge_weak_borders(labels: np.ndarray, boundary: np.ndarray, threshold: float) -> np.ndarray:
    """(H, W) labels with every two touching objects merged whose shared border has a mean
    boundary probability below ``threshold`` (:func:`border_means`): where the network does not
    see a contact between two pieces, they are one object (a seed split by a short stretch of
    doubtful boundary). Merges chain (union-find over the pairs)."""
    keys, means = border_means(labels, boundary)
    return merge_pairs(labels, keys[means < threshold])


def merge_pairs(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(H, W) labels (0 = none) with the objects of each (P, 2) pair of labels merged into the
    lower label of its group; merges chain (union-find)."""
    if not len(pairs):
        return labels
    parent = {int(v): int(v) for v in np.unique(labels[labels > 0])}

    def root(v: int) -> int:
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    for a, b in np.asarray(pairs).tolist():
        ra, rb = root(a), root(b)
        parent[max(ra, rb)] = min(ra, rb)
    lookup = np.arange(int(labels.max()) + 1)
    for v in parent:
        lookup[v] = root(v)
    merged: np.ndarray = lookup[labels]
    return merged


def vote_centres(labels: np.ndarray, votes: np.ndarray, heights: np.ndarray) -> dict[int, np.ndarray]:
    """Each object's centre as its cells vote for it: for every label of an (H, W) label map
    (0 = none), the median over its cells of (row + row offset, column + column offset, height
    + height offset), a (3,) array in cells, cells and metres. ``votes`` is (3, H, W): the row
    and column offsets in cells and the height offset in metres; ``heights`` (H, W) metres.
    The median, as a few cells of a piece (its rim, where the network is least sure which
    object a cell belongs to) vote far off."""
    rows, cols = np.indices(labels.shape)
    points = np.stack([rows + votes[0], cols + votes[1], heights + votes[2]])
    return {int(v): np.median(points[:, labels == v], axis=1) for v in np.unique(labels[labels > 0])}


def merge_agreeing_votes(
    labels: np.ndarray, votes: np.ndarray, heights: np.ndarray, max_px: float, max_height_m: float, max_rel: float | None = None
) -> np.ndarray:
    """(H, W) labels with 4-touching objects merged while their vote centres
    (:func:`vote_centres`) lie at most ``max_px`` cells apart across and ``max_height_m``
    metres apart in height: two pieces of one object split by the boundary. With ``max_rel``,
    at most ``max_rel`` times the radius (cells) of a disc of the larger piece's area across,
    too: two neighbouring objects' centres lie about the sum of their radii apart, two pieces
    of one object vote for about one point whatever its size. The closest agreeing pair merges
    first and the merged object's centre is voted again from all its cells, so a chain of
    pieces each close to the next does not join two objects whose own centres are far apart."""
    labels = labels.copy()
    nowhere = np.zeros(labels.shape, np.float32)
    while True:
        pairs, _ = border_means(labels, nowhere)
        if not len(pairs):
            return labels
        centres = vote_centres(labels, votes, heights)
        areas = np.bincount(labels.ravel())
        best: tuple[float, int, int] | None = None
        for a, b in pairs.tolist():
            across = math.hypot(*(centres[a][:2] - centres[b][:2]))
            bound = max_px if max_rel is None else min(max_px, max_rel * math.sqrt(max(areas[a], areas[b]) / math.pi))
            if across <= bound and abs(float(centres[a][2] - centres[b][2])) <= max_height_m and (best is None or across < best[0]):
                best = (across, a, b)
        if best is None:
            return labels
        labels[labels == best[2]] = best[1]


SMALL_SEED_RULES = ("contact", "height")
"""How :func:`instances_from_maps` tells a small seed group that is an object of its own."""


def instances_from_maps(
    foreground: np.ndarray,
    boundary: np.ndarray,
    fg_threshold: float,
    boundary_threshold: float,
    min_seed_px: int,
    min_area_px: int,
    merge_threshold: float | None = None,
    heights: np.ndarray | None = None,
    small_seed_px: int | None = None,
    seed_step_m: float = 0.015,
    core: np.ndarray | None = None,
    core_threshold: float = 0.5,
    min_core_px: int = 3,
    small_seed_rule: str = "contact",
    seed_contact: float = 0.7,
    votes: np.ndarray | None = None,
    vote_merge_px: float = 3.0,
    vote_merge_m: float = 0.02,
    vote_merge_rel: float | None = None,
) -> np.ndarray:
    """(N, H, W) disjoint bool masks from (H, W) foreground and boundary probabilities
    (module docstring: seeds, grown over the foreground by :func:`grow_seeds`, small objects
    dropped).

    With ``small_seed_px``, a seed group of ``small_seed_px`` to ``min_seed_px`` cells is
    tentative: all seeds are grown, and it stays an object of its own when what it grew into
    passes ``small_seed_rule``; the others are grown over by their neighbours as without it.

    - ``"contact"``: the mean boundary probability over its border with every object it
      touches is at least ``seed_contact`` (:func:`border_means`). A small object that others
      lie against or on shows a few seed cells walled off by a contact the network is sure
      of; a piece of an object cut off by a doubtful stretch of boundary meets the rest of it
      where the network is not.
    - ``"height"`` (needs ``heights``, (H, W) metres; without them no group is tentative): its
      median height differs from each touching object's by at least ``seed_step_m``. A sliver
      of an object that others lie on shows between them lower than they are, by their
      thickness; two seeds cut out of one object meet at one height.

    A tentative group that touches no object is always kept (an isolated small object).

    With ``core`` ((H, W) probabilities of a core head), the seeds are the foreground cells whose
    core probability exceeds ``core_threshold``, in 4-connected groups of at least
    ``min_core_px`` cells; ``min_seed_px``, ``boundary_threshold`` and the small-seed rule then
    play no part (the boundary still orders the flood).

    With ``votes`` ((3, H, W): a vote head's offsets to the object's centre, rows and columns in
    cells, height in metres) and ``heights``, touching objects whose vote centres agree within
    ``vote_merge_px`` cells (and ``vote_merge_rel`` times the larger one's radius) across and
    ``vote_merge_m`` metres in height are merged
    (:func:`merge_agreeing_votes`), after the small seeds are settled and before a weak-border
    merge."""
    if small_seed_rule not in SMALL_SEED_RULES:
        raise ValueError(f"small_seed_rule must be one of {SMALL_SEED_RULES}, got {small_seed_rule!r}")
    fg = foreground > fg_threshold
    if core is not None:
        seeds = fg & (core > core_threshold)
        min_seed_px, small_seed_px = min_core_px, None
    else:
        seeds = fg & (boundary < boundary_threshold)
    if small_seed_rule == "height" and heights is None:
        small_seed_px = None
    _, seed_labels, stats, _ = cv2.connectedComponentsWithStats(seeds.astype(np.uint8), connectivity=4)
    areas = stats[:, cv2.CC_STAT_AREA]
    lowest = min_seed_px if small_seed_px is None else min(small_seed_px, min_seed_px)
    tentative = [int(v) for v in np.flatnonzero((areas >= lowest) & (areas < min_seed_px)) if v > 0]
    small = np.flatnonzero(areas < lowest)
    seed_labels[np.isin(seed_labels, small[small > 0])] = 0
    if not (seed_labels > 0).any():
        return np.zeros((0, *fg.shape), dtype=bool)
    labels = grow_seeds(seed_labels, fg, boundary)
    if tentative:
        if small_seed_rule == "contact":
            pairs, means = border_means(labels, boundary)
            weak = {int(v) for v in pairs[means < seed_contact].ravel()}
            rejected = [v for v in tentative if v in weak]
        else:
            assert heights is not None  # no group is tentative without them
            rejected = [v for v in tentative if not _stands_apart(labels, v, heights, seed_step_m)]
        if rejected:
            seed_labels[np.isin(seed_labels, rejected)] = 0
            labels = grow_seeds(seed_labels, fg, boundary)
    if votes is not None and heights is not None:
        labels = merge_agreeing_votes(labels, votes, heights, vote_merge_px, vote_merge_m, vote_merge_rel)
    if merge_threshold is not None:
        labels = merge_weak_borders(labels, boundary, merge_threshold)
    values = [v for v in np.unique(labels) if v > 0]
    if not values:
        return np.zeros((0, *fg.shape), dtype=bool)
    masks = np.stack([labels == v for v in values])
    kept: np.ndarray = masks[masks.sum(axis=(1, 2)) >= max(min_area_px, 1)]
    return kept


def _stands_apart(labels: np.ndarray, value: int, heights: np.ndarray, step_m: float) -> bool:
    """Whether object ``value`` of an (H, W) label map differs in median height by at least
    ``step_m`` metres from every object it 4-touches (True when it touches none)."""
    region = labels == value
    ring = cv2.dilate(region.astype(np.uint8), np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)).astype(bool) & ~region
    own = float(np.median(heights[region]))
    for other in np.unique(labels[ring]):
        if other > 0 and abs(float(np.median(heights[labels == other])) - own) < step_m:
            return False
    return True


@dataclass
class LearnedSegmenter:
    """The :class:`~unveiler.perception.segmentation.Segmenter` of the module docstring.

    Args:
        weights: a checkpoint path or a shipped file name (default: the shipped
            ``segmenter-unet.safetensors``).
        fg_threshold, boundary_threshold: probabilities above which a cell is foreground, and
            below which a foreground cell is a seed.
        min_seed_px: seed groups smaller than this many cells are not objects of their own.
        min_area_px: the smallest object kept, in cells.
        merge_threshold: when set, touching objects whose shared border has a mean boundary
            probability below it are merged (:func:`merge_weak_borders`), against objects split
            into pieces; off by default: on the held-out training-split views of the four
            collections (compact and household) 0.3 / 0.4 / 0.5 / 0.6 changed precision and
            recall by at most 0.01-0.03 either way (those views split few objects).
        small_seed_px: when set, seed groups of this many to ``min_seed_px`` cells (none when it
            is not below ``min_seed_px``) are objects of their own where they pass
            ``small_seed_rule`` (:func:`instances_from_maps`): a small or mostly hidden object
            that shows only a few cells away from contacts. None, or a value not below
            ``min_seed_px`` (``small_seed_px=15`` on a command line), keeps none.
        small_seed_rule: ``"contact"``: such a group is walled off from every object it
            touches by a mean boundary probability of at least ``seed_contact``; ``"height"``:
            it stands apart in median height from every object it touches by ``seed_step_m``
            metres (the visible sliver of an object that others lie on).
        seed_contact: the "contact" rule's least mean boundary probability of a border.
        seed_step_m: the "height" rule's step.
        core_threshold, min_core_px: with weights of a network with a core head
            (``SegmenterNetConfig.seed_head``), the core probability above which a foreground
            cell is a seed, and the fewest cells of a seed group; the boundary seeds
            (``boundary_threshold``, ``min_seed_px``, ``small_seed_px``) are then not used.
        core_seeds: with a core head, seed from its cores; False seeds from the boundary as a
            network without one does (to compare the two on the same weights).
        vote_merge_px, vote_merge_m: with weights of a network with a vote head
            (``SegmenterNetConfig.vote_head``), touching objects whose vote centres lie within
            this many cells across and metres in height are one object
            (:func:`merge_agreeing_votes`); None or 0 (``vote_merge_px=0`` on a command line)
            merges none, to compare with and without on the same weights. 5 cells and 2 cm
            were chosen with segmenter-6's weights on held-out views by a rule fixed before it
            was trained (``reports/perception/held-out/segmenter-6-rule.md``): of 0, 2, 3 and 5
            cells at 2 cm and 3 cells at 4 cm, the best F1 on validation-split scenes of held-out
            random shapes (0.743, 0.758, 0.773, 0.799, 0.787) among the settings that kept F1 on
            the partial-occlusion validation views within 0.003 of segmenter-5's and on every
            training collection within 0.01.
        vote_merge_rel: when set, the agreement across is also at most this many times the
            radius (cells) of a disc of the larger piece's area (:func:`merge_agreeing_votes`).
            0.5 with 5 cells was chosen in a second round on the same held-out views, by a rule
            fixed before it was scored (``held-out/segmenter-6-relative-rule.md``: the first
            rule, and recall on the partial-occlusion views within 0.003 of segmenter-5's,
            which 5 cells alone missed, 0.964 against 0.972): F1 on the held-out random shapes
            0.781 (8 cells with 0.5: 0.778; with 0.35: 0.768, under the first rule's bound),
            recall on the partial views 0.973.
        threads: torch threads for the forward pass (None: leave torch's setting).
        allow_random: without weights, keep the random initialisation (tests only).

    The post-processing defaults were chosen with a first model's weights on the validation
    shards of its training collections (held-out training-split scenes, 222 views; never the
    evaluation cases), and kept for the shipped weights after ``unveiler segmenter-validation``
    found no better setting on held-out training- and validation-split views (seeds of 8 cells,
    or of 5 with ``merge_threshold=0.5``, moved F1 on the partial-occlusion validation views by
    at most 0.003, and traded precision for recall elsewhere; ``reports/perception/held-out``).
    The first sweep: boundary threshold 0.3 / 0.5 / 0.7 with seeds of at least 15 cells gave
    precision / recall 0.955 / 0.962, 0.963 / 0.953 and 0.962 / 0.927 on the oblique views and
    0.983 / 0.989, 0.980 / 0.987 and 0.982 / 0.980 top-down; seeds of 3 cells at 0.3 gave 0.900
    / 0.963 oblique (more splits); the smallest object 8 or 16 cells changed nothing.

    The small seeds (``small_seed_px`` 8, the "contact" rule at 0.7) came later, with the
    weights shipped before the current ones (kept since), from exported **tuning** scenes (validation seeds, seen objects, 9-12 objects, top-down, 45 and 30
    degrees; 240 scenes through ``heightmap_from_rgbd``): most objects no mask found there
    were small or mostly hidden ones (8-50 cells) grown into a neighbour's mask, with a seed of
    9-14 cells walled off by a sure contact (mean boundary 0.8-1.0). Seeds of 8 cells alone
    raised recall on those scenes from 0.882-0.982 to 0.927-0.990 and cost precision (0.944-1.000
    against 0.961-1.000); the contact rule kept that recall at a smaller cost (0.954-1.000).
    Seeds of 5, and a rule at 0.6 or 0.8, were no better. On the held-out
    views (``reports/perception/held-out/contact-seeds.md``) it moved pooled precision / recall
    per collection by -0.010..0 / 0..+0.008 (partial-occlusion validation views 0.981 / 0.971
    -> 0.978 / 0.978).
    """

    weights: str | Path | None = None
    fg_threshold: float = 0.5
    boundary_threshold: float = 0.3
    min_seed_px: int = 15
    min_area_px: int = 8
    merge_threshold: float | None = None
    small_seed_px: int | None = 8
    small_seed_rule: str = "contact"
    seed_contact: float = 0.7
    seed_step_m: float = 0.015
    core_threshold: float = 0.5
    min_core_px: int = 3
    core_seeds: bool = True
    vote_merge_px: float | None = 5.0
    vote_merge_m: float = 0.02
    vote_merge_rel: float | None = 0.5
    threads: int | None = None
    allow_random: bool = False
    config: SegmenterNetConfig = field(default_factory=SegmenterNetConfig)

    def __post_init__(self) -> None:
        if self.merge_threshold is not None and not 0 < self.merge_threshold < 1:
            raise ValueError(f"LearnedSegmenter.merge_threshold must be a probability in (0, 1) or None, got {self.merge_threshold}")
        if self.small_seed_rule not in SMALL_SEED_RULES:
            raise ValueError(f"LearnedSegmenter.small_seed_rule must be one of {SMALL_SEED_RULES}, got {self.small_seed_rule!r}")
        for name in ("fg_threshold", "boundary_threshold", "core_threshold", "seed_contact"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"LearnedSegmenter.{name} must be a probability in (0, 1), got {getattr(self, name)}")
        for name in ("min_seed_px", "min_area_px", "min_core_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"LearnedSegmenter.{name} must be >= 1 cell, got {getattr(self, name)}")
        if self.small_seed_px is not None and self.small_seed_px < 1:
            raise ValueError(f"LearnedSegmenter.small_seed_px must be None or >= 1 cell, got {self.small_seed_px}")
        for name in ("vote_merge_px", "vote_merge_m", "vote_merge_rel"):
            value = getattr(self, name)
            if name != "vote_merge_m" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"LearnedSegmenter.{name} must be a number >= 0 (vote_merge_px=0 merges none), got {value!r}")
        if not self.seed_step_m > 0:
            raise ValueError(f"LearnedSegmenter.seed_step_m must be positive metres, got {self.seed_step_m}")
        default = Path(str(resources.files("unveiler.assets") / "weights" / SHIPPED_WEIGHTS))
        path = checkpoint_path(self.weights, default)
        if path.is_file():  # the network is built the way its checkpoint was trained
            self.config = _stored_config(path)
        self.network = seeded_network(lambda: build_network(self.config), 0)
        self.metadata = load_for_inference(
            self.network,
            self.weights,
            default,
            KIND,
            self.config.to_dict(),
            self.allow_random,
            "unveiler train-segmenter --data DIR --out DIR",
            legacy={"seed_head": False, "vote_head": False},  # checkpoints written before the core and vote heads
        )

    def probabilities(self, heightmap: np.ndarray, color: np.ndarray | None = None, unknown: np.ndarray | None = None) -> np.ndarray:
        """(C, H, W) float32 probabilities of one heightmap, one map per output in
        ``config.outputs`` order: foreground, boundary (and core with a core head)."""
        return self.maps(heightmap, color, unknown)[0]

    def maps(self, heightmap: np.ndarray, color: np.ndarray | None = None, unknown: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """One forward pass: the (C, H, W) probabilities of :meth:`probabilities`, and with a
        vote head its (3, H, W) float32 votes (offsets to the object's centre: rows and
        columns in cells, height in metres; 0 in unknown cells), else None."""
        heights = np.asarray(heightmap, dtype=np.float32)
        if heights.ndim != 2:
            raise PerceptionError(f"heightmap must be (H, W), got {heights.shape}")
        if not np.all(np.isfinite(heights)):
            raise PerceptionError("heightmap has NaN or infinite cells")
        if color is not None:
            color = np.asarray(color)
            if color.shape != (*heights.shape, 3) or color.dtype != np.uint8:
                raise PerceptionError(f"color must be {(*heights.shape, 3)} uint8, got {color.shape} {color.dtype}")
        observed = np.ones(heights.shape, bool)
        if unknown is not None:
            unknown = np.asarray(unknown)
            if unknown.shape != heights.shape or unknown.dtype != np.bool_:
                raise PerceptionError(f"unknown must be {heights.shape} bool, got {unknown.shape} {unknown.dtype}")
            observed = ~unknown
        x = torch.from_numpy(network_inputs(heights, color, observed, self.config.height_scale))[None]
        previous = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                out = self.network(x)[0]
                if out.shape[0] != self.config.channels:
                    raise PerceptionError(f"the segmenter's network gave {out.shape[0]} output maps, its configuration {self.config.channels}")
                count = len(self.config.outputs)
                probs = torch.sigmoid(out[:count]).numpy()
                raw_votes = out[count:].numpy()
        finally:
            if self.threads is not None:
                torch.set_num_threads(previous)
        unseen = {"foreground": 0.0, "boundary": 1.0, CORE_OUTPUT: 0.0}  # nothing is known to be an object there
        probs[:, ~observed] = np.array([unseen[name] for name in self.config.outputs], np.float32)[:, None]
        if not self.config.vote_head:
            return probs, None
        votes = raw_votes * self.config.vote_scale * observed
        return probs, votes.astype(np.float32)

    def segment(self, heightmap: np.ndarray, color: np.ndarray | None = None, unknown: np.ndarray | None = None) -> np.ndarray:
        """(N, H, W) bool disjoint masks of the objects in ``heightmap`` ((H, W) metres), with
        optional ``color`` ((H, W, 3) uint8) and ``unknown`` ((H, W) bool, cells no camera saw)."""
        probs, votes = self.maps(heightmap, color, unknown)
        return instances_from_maps(
            probs[0],
            probs[1],
            self.fg_threshold,
            self.boundary_threshold,
            self.min_seed_px,
            self.min_area_px,
            self.merge_threshold,
            np.asarray(heightmap, np.float32),
            self.small_seed_px,
            self.seed_step_m,
            probs[2] if self.config.seed_head and self.core_seeds else None,
            self.core_threshold,
            self.min_core_px,
            self.small_seed_rule,
            self.seed_contact,
            votes if self.vote_merge_px else None,
            self.vote_merge_px or 0.0,
            self.vote_merge_m,
            self.vote_merge_rel,
        )


def _stored_config(path: Path) -> SegmenterNetConfig:
    """The network configuration the checkpoint at ``path`` was trained with."""
    metadata = read_metadata(path)
    if metadata.get("kind") != KIND:
        raise CheckpointError(f"{path} holds a {metadata.get('kind')!r} checkpoint, not {KIND!r}")
    stored = metadata.get("config", {})
    try:
        return SegmenterNetConfig(
            name=str(stored["name"]),
            widths=tuple(int(w) for w in stored["widths"]),
            height_scale=float(stored["height_scale"]),
            seed_head=bool(stored.get("seed_head", False)),  # checkpoints before the core head have none
            vote_head=bool(stored.get("vote_head", False)),  # nor before the vote head
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise PerceptionError(f"{path}: its configuration is not a segmenter's ({exc})") from None
