"""Training data for a learned instance segmenter: heightmaps of randomised simulated scenes
seen by randomised RGB-D cameras, with the true instance labels.

Each example is what a real camera's frame becomes in :mod:`unveiler.perception` (the heightmap
and colour map of the workspace, the cells some depth point fell into) and the simulator's
visible-instance label map in the same frame. What is randomised, per view (all drawn from one
seeded generator, so a shard is the same on every run):

- the camera: top-down (elevation 75-90 degrees) or oblique (30-75), any azimuth, 0.4-1.2 m
  from the table centre, 640 x 480 with fx = fy in 380-620 px; or the simulator's own two-camera
  rig (top and front, 256 x 256, noise-free: what ``ClutterEnv`` observes);
- the sensor: the exported scenes' depth errors (:class:`~unveiler.sim.export.SensorModel`:
  z^2 noise, dropout, edge dropout, whole millimetres) at a random strength, and a pose error of
  up to ``pose_error_deg`` / ``pose_error_m`` (what a table calibration leaves);
- appearance: every object's colour (or the simulator's own palette, so that the shipped cases'
  look is in the data), a procedural texture on some of them (stripes, checkers, blotches,
  printed labels, gradients; the world is built ``textured`` so that they show as patterns on
  the objects, as a real carton's print does), the table's and the floor's
  colours, a few distractor boxes on the floor beyond the table, the light's direction, colour
  and coefficients, shadows on or off;
- the scene: N objects of a seen object set (compact and household scale, or the random
  compound shapes of :mod:`unveiler.sim.shapes`, no family a model could learn), any occlusion
  level, and a second pair of views after one to three random objects were removed and the
  rest settled (the states an episode passes through).

Shards (``shard-000000.npz`` for scenes 0-9 of the collection, ...) hold ``heightmap`` (S, H, W)
float16 metres, ``color`` (S, H, W, 3) uint8, ``observed`` (S, H, W) bool and ``labels`` (S, H,
W) int16 (0 = no object, 1..K = instances, -1 = object cells of an instance too small to count,
MIN_MASK_AREA of :mod:`unveiler.sim.observe`), plus ``views`` (S, 4) float32: camera kind (0 rig,
1 top-down, 2 oblique), elevation (degrees), distance (metres), noise scale. Each is written to a
temporary file and renamed; a rerun skips the shards that exist (resumable).
"""

from __future__ import annotations

import json
import math
import tempfile
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet

from unveiler.core.geometry import Workspace
from unveiler.core.records import atomic_path, write_text_atomic
from unveiler.core.seeding import split_seed
from unveiler.perception import CameraView, fuse_views
from unveiler.perception.heightmap import FusedHeightmap
from unveiler.sim.cameras import SimCamera, default_cameras
from unveiler.sim.export import SensorModel
from unveiler.sim.observe import instance_labels
from unveiler.sim.scenes import OCCLUSION_LEVELS, SceneError, SceneSpec, generate_scene, instantiate
from unveiler.sim.world import FLOOR_Z, TABLE_SIZE, SimulationFault, World

SCHEMA = "unveiler.segmentation-data/1"
SCENES_PER_SHARD = 10
CAMERA_KINDS = {"rig": 0, "top": 1, "oblique": 2}


@dataclass(frozen=True)
class SegmentationDataConfig:
    """What :func:`collect_segmentation_data` renders (module docstring); angles in degrees,
    lengths in metres.

    Attributes:
        split: the seed split scenes come from (training data: ``"train"``).
        scenes: scenes to build; each gives ``views_per_state`` views before and after a removal.
        first_scene: index of the first scene's seed in the split.
        object_sets: seen object sets, one drawn per scene.
        n_objects: (lo, hi) object counts.
        occlusions: target occlusion levels, one drawn per scene.
        views_per_state: views rendered of each of the two states of a scene.
        rig_share, top_share: shares of views from the simulator's rig and from a top-down
            camera (the rest are oblique).
        elevation_top, elevation_oblique, distance: ranges the camera is drawn from.
        focal: range of fx = fy in pixels at ``width`` x ``height``.
        pose_error_deg, pose_error_m: the largest calibration error added to a camera's pose.
        noise_at_1m, dropout, edge_dropout, edge_jump: the depth errors of
            :class:`~unveiler.sim.export.SensorModel`, each view's scaled by a factor in 0.5-2.
        palette_share: share of scenes that keep the simulator's own object colours.
        texture_share: share of objects given a procedural texture.
    """

    split: str = field(default="train", metadata={"help": "the seed split scenes come from (train, val or eval)", "choices": ("train", "val", "eval")})
    scenes: int = field(default=600, metadata={"help": "scenes to build (each gives views before and after a removal)"})
    first_scene: int = field(default=0, metadata={"help": "index of the first scene's seed in the split"})
    object_sets: tuple[str, ...] = field(default=("seen", "household-seen"), metadata={"help": "object sets, one drawn per scene"})
    n_objects: tuple[int, int] = field(default=(2, 12), metadata={"help": "object counts LO HI", "metavar": ("LO", "HI")})
    occlusions: tuple[str, ...] = field(default=OCCLUSION_LEVELS, metadata={"help": "target occlusion levels, one drawn per scene"})
    views_per_state: int = field(default=2, metadata={"help": "views rendered of each of a scene's two states"})
    rig_share: float = field(default=0.2, metadata={"help": "share of views from the simulator's own top + front rig"})
    top_share: float = field(default=0.3, metadata={"help": "share of views from a top-down camera (the rest are oblique)"})
    elevation_top: tuple[float, float] = field(default=(75.0, 90.0), metadata={"help": "top-down camera elevation range, degrees", "metavar": ("LO", "HI")})
    elevation_oblique: tuple[float, float] = field(default=(30.0, 75.0), metadata={"help": "oblique camera elevation range, degrees", "metavar": ("LO", "HI")})
    distance: tuple[float, float] = field(default=(0.4, 1.2), metadata={"help": "camera distance range from the table centre, metres", "metavar": ("LO", "HI")})
    width: int = field(default=640, metadata={"help": "image width, pixels"})
    height: int = field(default=480, metadata={"help": "image height, pixels"})
    focal: tuple[float, float] = field(default=(380.0, 620.0), metadata={"help": "fx = fy range, pixels", "metavar": ("LO", "HI")})
    pose_error_deg: float = field(default=1.0, metadata={"help": "largest calibration error of the camera's rotation, degrees"})
    pose_error_m: float = field(default=0.005, metadata={"help": "largest calibration error of the camera's position per axis, metres"})
    palette_share: float = field(default=0.3, metadata={"help": "share of scenes that keep the simulator's own object colours"})
    texture_share: float = field(default=0.4, metadata={"help": "share of objects given a procedural texture"})
    noise_at_1m: float = field(default=0.002, metadata={"help": "depth noise sigma at 1 m, metres (sigma = this x z^2; scaled per view by 0.5-2)"})
    dropout: float = field(default=0.01, metadata={"help": "share of depth pixels missing at random (scaled per view by 0.5-2)"})
    edge_dropout: float = field(default=0.3, metadata={"help": "share of depth-edge pixels missing (scaled per view by 0.5-2, at most 1)"})
    edge_jump: float = field(default=0.01, metadata={"help": "depth jump to a neighbour that makes a pixel an edge, metres"})

    def __post_init__(self) -> None:
        if self.scenes < 1 or self.first_scene < 0 or self.views_per_state < 1:
            raise ValueError(
                f"SegmentationDataConfig: scenes and views_per_state must be >= 1 and first_scene >= 0, got {self.scenes}, {self.views_per_state}, {self.first_scene}"
            )
        lo, hi = self.n_objects
        if not 1 <= lo <= hi <= 20:
            raise ValueError(f"SegmentationDataConfig.n_objects must be (lo, hi) with 1 <= lo <= hi <= 20, got {self.n_objects}")
        bad = [o for o in self.occlusions if o not in OCCLUSION_LEVELS]
        if bad or not self.occlusions:
            raise ValueError(f"SegmentationDataConfig.occlusions must be among {OCCLUSION_LEVELS}, got {self.occlusions}")
        for name in ("rig_share", "top_share", "palette_share", "texture_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"SegmentationDataConfig.{name} must be a fraction in [0, 1], got {getattr(self, name)}")
        if self.rig_share + self.top_share > 1:
            raise ValueError(f"SegmentationDataConfig: rig_share + top_share must be at most 1, got {self.rig_share} + {self.top_share}")
        for name in ("elevation_top", "elevation_oblique"):
            a, b = getattr(self, name)
            if not 0 < a <= b <= 90:
                raise ValueError(f"SegmentationDataConfig.{name} must be (lo, hi) degrees in (0, 90], got {(a, b)}")
        if self.split not in ("train", "val", "eval"):
            raise ValueError(f"SegmentationDataConfig.split must be train, val or eval, got {self.split!r}")
        for name in ("width", "height"):
            if getattr(self, name) < 16:
                raise ValueError(f"SegmentationDataConfig.{name} must be at least 16 pixels, got {getattr(self, name)}")
        for name in ("pose_error_deg", "pose_error_m", "noise_at_1m", "edge_jump"):
            if getattr(self, name) < 0:
                raise ValueError(f"SegmentationDataConfig.{name} must be non-negative, got {getattr(self, name)}")
        for name in ("dropout", "edge_dropout"):
            if not 0 <= getattr(self, name) <= 0.5:
                raise ValueError(f"SegmentationDataConfig.{name} must be a fraction in [0, 0.5] (it is scaled by up to 2 per view), got {getattr(self, name)}")
        if not 0 < self.distance[0] <= self.distance[1] or not 0 < self.focal[0] <= self.focal[1]:
            raise ValueError(f"SegmentationDataConfig: distance and focal must be positive (lo, hi) ranges, got {self.distance}, {self.focal}")


TEXTURE_KINDS = ("stripes", "checkers", "blotches", "label", "gradient")


def _random_textures(folder: Path, rng: np.random.Generator, count: int = 30) -> list[Path]:
    """``count`` 128 x 128 PNG textures for pybullet's loadTexture, which reads only files:
    stripes, checkers, blotches, printed labels (coloured panels and letters on a ground, as
    on a carton or a can) and noisy gradients, cycling through :data:`TEXTURE_KINDS`."""
    paths = []
    size = 128
    yy, xx = np.mgrid[0:size, 0:size]
    for k in range(count):
        base, other = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
        kind = TEXTURE_KINDS[k % len(TEXTURE_KINDS)]
        if kind in ("stripes", "checkers", "blotches"):
            period = int(rng.integers(8, 32))
            if kind == "stripes":
                angle = rng.uniform(0, math.pi)
                pattern = ((xx * math.cos(angle) + yy * math.sin(angle)) // period) % 2 == 0
            elif kind == "checkers":
                pattern = ((xx // period) + (yy // period)) % 2 == 0
            else:
                noise = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), float(rng.uniform(3, 10)))
                pattern = noise > np.median(noise)
            image = np.where(pattern[..., None], base, other).astype(np.uint8)
        elif kind == "label":
            image = np.empty((size, size, 3), np.uint8)
            image[:] = base
            for _ in range(int(rng.integers(1, 4))):
                x0, y0 = (int(v) for v in rng.integers(0, size - 16, 2))
                x1, y1 = x0 + int(rng.integers(16, size - x0 + 1)), y0 + int(rng.integers(8, (size - y0) // 2 + 9))
                cv2.rectangle(image, (x0, y0), (x1, y1), [int(v) for v in rng.integers(0, 256, 3)], thickness=-1)
            for _ in range(int(rng.integers(1, 4))):
                text = "".join(chr(int(c)) for c in rng.integers(65, 91, int(rng.integers(3, 9))))
                origin = (int(rng.integers(0, size // 2)), int(rng.integers(16, size)))
                cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.4, 1.2)), [int(v) for v in other], int(rng.integers(1, 3)))
        else:
            ramp = (xx * rng.uniform(-1, 1) + yy * rng.uniform(-1, 1)) / size
            ramp = (ramp - ramp.min()) / max(float(np.ptp(ramp)), 1e-6)
            image = (base * ramp[..., None] + other * (1 - ramp[..., None]) + rng.normal(0, 12, (size, size, 3))).clip(0, 255).astype(np.uint8)
        path = folder / f"texture-{k}.png"
        cv2.imwrite(str(path), image)
        paths.append(path)
    return paths


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation about the unit ``axis`` by ``angle`` radians (Rodrigues)."""
    vector = np.asarray(axis, dtype=np.float64) * angle
    matrix, _ = cv2.Rodrigues(vector)
    return np.asarray(matrix)


class SceneRenderer:
    """One simulator world that builds scenes and renders randomised views of them
    (module docstring). ``close()`` frees the physics server and the texture files."""

    def __init__(self, config: SegmentationDataConfig, workspace: Workspace | None = None) -> None:
        self.config = config
        self.workspace = workspace or Workspace()
        self.world = World(textured=True)  # object textures render as patterns, not one colour
        self._scratch = tempfile.TemporaryDirectory(prefix="unveiler-textures-")
        self._texture_files = _random_textures(Path(self._scratch.name), np.random.default_rng(0))

    def close(self) -> None:
        self.world.close()
        self._scratch.cleanup()

    def _decorate(self, rng: np.random.Generator, bodies: Sequence[int]) -> None:
        """Colours, textures, the table, the floor and distractors beyond the table."""
        client, config = self.world.client, self.config
        textures = [client.loadTexture(str(path)) for path in self._texture_files]
        if rng.random() >= config.palette_share:
            for body in bodies:
                colour = [*rng.uniform(0.05, 1.0, 3).tolist(), 1.0]
                if rng.random() < config.texture_share:
                    client.changeVisualShape(body, -1, textureUniqueId=int(rng.choice(textures)), rgbaColor=colour)
                else:
                    client.changeVisualShape(body, -1, rgbaColor=colour)
        table = [*rng.uniform(0.1, 0.95, 3).tolist(), 1.0]
        client.changeVisualShape(self.world.table, -1, rgbaColor=table)
        if rng.random() < 0.5:
            client.changeVisualShape(self.world.table, -1, textureUniqueId=int(rng.choice(textures)), rgbaColor=table)
        floor = client.createVisualShape(pybullet.GEOM_BOX, halfExtents=[2.0, 2.0, 0.005], rgbaColor=[*rng.uniform(0.05, 0.9, 3).tolist(), 1.0])
        client.createMultiBody(0, -1, floor, basePosition=[0, 0, FLOOR_Z])
        for _ in range(int(rng.integers(0, 4))):
            angle, reach = rng.uniform(0, 2 * math.pi), rng.uniform(TABLE_SIZE / 2 + 0.1, TABLE_SIZE / 2 + 0.5)
            half = rng.uniform(0.03, 0.12, 3)
            box = client.createVisualShape(pybullet.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=[*rng.uniform(0.05, 0.95, 3).tolist(), 1.0])
            client.createMultiBody(0, -1, box, basePosition=[reach * math.cos(angle), reach * math.sin(angle), FLOOR_Z + half[2]])

    def _lighting(self, rng: np.random.Generator) -> dict[str, Any]:
        direction = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 2.0)]
        return {
            "lightDirection": direction,
            "lightColor": rng.uniform(0.7, 1.0, 3).tolist(),
            "lightAmbientCoeff": float(rng.uniform(0.3, 0.8)),
            "lightDiffuseCoeff": float(rng.uniform(0.2, 0.7)),
            "lightSpecularCoeff": float(rng.uniform(0.0, 0.4)),
            "shadow": int(rng.random() < 0.5),
        }

    def _camera(self, rng: np.random.Generator) -> tuple[str, SimCamera, float, float]:
        config = self.config
        draw = rng.random()
        kind = "rig" if draw < config.rig_share else "top" if draw < config.rig_share + config.top_share else "oblique"
        if kind == "rig":
            return kind, default_cameras()[0], 90.0, 0.5
        elevation = _uniform(rng, config.elevation_top if kind == "top" else config.elevation_oblique)
        distance = _uniform(rng, config.distance)
        aim = np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
        camera = SimCamera.orbit(
            math.radians(elevation), float(rng.uniform(0, 2 * math.pi)), distance, aim, config.width, config.height, _uniform(rng, config.focal)
        )
        return kind, camera, elevation, distance

    def _perturbed(self, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The pose a slightly wrong calibration reports for the camera."""
        config = self.config
        axis = rng.normal(size=3)
        out = pose.copy()
        out[:3, :3] = _rotation(axis / np.linalg.norm(axis), math.radians(float(rng.uniform(0, config.pose_error_deg)))) @ pose[:3, :3]
        out[:3, 3] += rng.uniform(-config.pose_error_m, config.pose_error_m, 3)
        return out

    def view(self, rng: np.random.Generator) -> tuple[FusedHeightmap, np.ndarray]:
        """One randomised view of the current world: the fused heightmap (labels = body ids)
        and its (4,) description (kind, elevation, distance, noise scale)."""
        kind, camera, elevation, distance = self._camera(rng)
        bodies = set(self.world.objects)
        lighting = self._lighting(rng)
        if kind == "rig":
            views = []
            for cam in default_cameras():
                depth, colour, segmentation = cam.render(self.world, lighting)
                labels = np.where(np.isin(segmentation, list(bodies)), segmentation, -1).astype(np.int32)
                views.append(CameraView(np.where(depth < 0.999 * 2.0, depth, 0.0).astype(np.float32), cam.intrinsics, cam.pose, colour, labels))
            return fuse_views(views, self.workspace), np.array([CAMERA_KINDS[kind], elevation, distance, 0.0], np.float32)
        depth, colour, segmentation = camera.render(self.world, lighting)
        scale = float(rng.uniform(0.5, 2.0))
        config = self.config
        sensor = SensorModel(
            noise_at_1m=config.noise_at_1m * scale,
            dropout=config.dropout * scale,
            edge_dropout=min(1.0, config.edge_dropout * scale),
            edge_jump=config.edge_jump,
        )
        far = depth >= 0.999 * 2.0
        millimetres = sensor.corrupt(np.where(far, 0.0, depth).astype(np.float64), rng)
        labels = np.where(np.isin(segmentation, list(bodies)), segmentation, -1).astype(np.int32)
        view = CameraView(millimetres.astype(np.float32) / 1000.0, camera.intrinsics, self._perturbed(camera.pose, rng), colour, labels)
        return fuse_views([view], self.workspace), np.array([CAMERA_KINDS[kind], elevation, distance, scale], np.float32)

    def scene_examples(self, seed: int) -> Iterator[tuple[FusedHeightmap, np.ndarray]]:
        """The views of one scene (``views_per_state`` before and after a removal); raises
        SceneError when no scene can be built from ``seed``."""
        config = self.config
        rng = np.random.default_rng([seed, 31])
        lo, hi = config.n_objects
        n = int(rng.integers(lo, hi + 1))
        occlusion = str(rng.choice(config.occlusions)) if n >= 2 else "none"
        spec = SceneSpec(n_objects=(n, n), occlusion=occlusion, object_set=str(rng.choice(config.object_sets)), max_attempts=10)
        case = generate_scene(spec, seed, self.workspace)
        self.world.reset()
        bodies = instantiate(self.world, case)
        self._decorate(rng, bodies)
        for _ in range(config.views_per_state):
            yield self.view(rng)
        present = list(self.world.objects)
        if len(present) > 1:
            for body in rng.choice(present, size=int(rng.integers(1, min(3, len(present) - 1) + 1)), replace=False):
                self.world.remove_object(int(body))
            self.world.settle()
            for _ in range(config.views_per_state):
                yield self.view(rng)


def _shard_path(out: Path, shard: int) -> Path:
    return out / f"shard-{shard:06d}.npz"


def render_shard(renderer: SceneRenderer, shard: int, out: Path) -> dict[str, Any]:
    """Render scenes ``shard * SCENES_PER_SHARD`` .. of the collection into one shard file;
    returns its counts (scenes that could not be built are skipped and counted)."""
    config = renderer.config
    arrays: dict[str, list[np.ndarray]] = {"heightmap": [], "color": [], "observed": [], "labels": [], "views": []}
    errors = []
    for scene in range(shard * SCENES_PER_SHARD, min((shard + 1) * SCENES_PER_SHARD, config.scenes)):
        seed = split_seed(config.split, config.first_scene + scene)  # type: ignore[arg-type]
        try:
            examples = list(renderer.scene_examples(seed))
        except (SceneError, SimulationFault) as exc:  # one scene that cannot be built or settled costs that scene only
            errors.append(f"seed {seed}: {type(exc).__name__}: {exc}")
            continue
        for fused, view in examples:
            arrays["heightmap"].append(fused.heightmap.astype(np.float16))
            arrays["color"].append(fused.color)
            arrays["observed"].append(fused.observed)
            arrays["labels"].append(instance_labels(fused))
            arrays["views"].append(view)
    path = _shard_path(out, shard)
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        stacked: dict[str, Any] = {k: np.stack(v) if v else np.zeros((0,)) for k, v in arrays.items()}
        np.savez_compressed(handle, **stacked)
    return {"shard": shard, "examples": len(arrays["heightmap"]), "scene_errors": errors}


def _worker_setup(config: SegmentationDataConfig) -> SceneRenderer:
    return SceneRenderer(config)


def _worker_task(renderer: SceneRenderer, task: tuple[int, str]) -> dict[str, Any]:
    shard, out = task
    return render_shard(renderer, shard, Path(out))


def collect_segmentation_data(config: SegmentationDataConfig, out: str | Path, workers: int = 2, progress: bool = True) -> dict[str, Any]:
    """Render the collection into ``out`` (resumable: existing shards are kept; a collection
    with other settings in ``out`` is refused). Returns totals."""
    import functools

    from tqdm import tqdm

    from unveiler.core.workers import WorkerPool

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"schema": SCHEMA, "config": json.loads(json.dumps(asdict(config)))}
    spec_path = out / "collection.json"
    if spec_path.exists():
        previous = json.loads(spec_path.read_text(encoding="utf-8"))
        if previous != settings:
            raise ValueError(f"{spec_path}: {out} holds a collection with other settings; use another --out or the same settings to resume")
    else:
        write_text_atomic(spec_path, json.dumps(settings, indent=1))
    shards = [s for s in range(math.ceil(config.scenes / SCENES_PER_SHARD)) if not _shard_path(out, s).exists()]
    totals: dict[str, Any] = {"shards_written": 0, "examples": 0, "scene_errors": [], "failed_shards": []}
    with WorkerPool(functools.partial(_worker_setup, config), workers, teardown=SceneRenderer.close) as pool:
        for result in tqdm(pool.results(_worker_task, [(s, str(out)) for s in shards]), total=len(shards), disable=not progress, desc="shards"):
            if result.error is not None:
                totals["failed_shards"].append(f"shard {shards[result.index]}: {result.error}")
                continue
            assert result.value is not None
            totals["shards_written"] += 1
            totals["examples"] += result.value["examples"]
            totals["scene_errors"].extend(result.value["scene_errors"])
    return totals


def load_segmentation_data(folder: str | Path) -> dict[str, np.ndarray]:
    """Every shard of a collection, concatenated (arrays as in the module docstring, and
    ``shard_index`` (S,): the shard each example came from). A shard that cannot be read is
    skipped with its name in the returned ``"skipped"`` list."""
    folder = Path(folder)
    files = sorted(folder.glob("shard-*.npz"))
    if not files:
        raise FileNotFoundError(f"{folder}: no segmentation shards (shard-*.npz); make them with unveiler collect-segmentation")
    parts: dict[str, list[np.ndarray]] = {}
    skipped = []
    for path in files:
        try:
            with np.load(path, allow_pickle=False) as data:
                loaded = {k: data[k] for k in ("heightmap", "color", "observed", "labels", "views")}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            skipped.append(f"{path.name}: {type(exc).__name__}: {exc}")
            continue
        if loaded["heightmap"].ndim != 3:
            continue  # a shard whose scenes all failed holds no examples
        for k, v in loaded.items():
            parts.setdefault(k, []).append(v)
        parts.setdefault("shard_index", []).append(np.full(len(loaded["labels"]), int(path.stem.removeprefix("shard-"))))
    if not parts:
        raise ValueError(f"{folder}: no readable shard with examples ({len(skipped)} unreadable: {skipped[:3]})")
    result: dict[str, Any] = {k: np.concatenate(v) for k, v in parts.items()}
    result["skipped"] = skipped
    return result
