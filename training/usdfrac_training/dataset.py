"""The training dataset on disk: deterministic, resumable generation and the loader.

Layout of a dataset folder (see training/README.md for every array):

    manifest.json                   generator version and configuration; a resumed run must match it
    shapes/<shape_id>.npz           per shape: tet mesh, fracture modes, atoms, the simulated fractures (tet labels)
    examples/<shape_id>_t<jj>.npz   per Voronoi tessellation of a shape: piece arrays, contact graph, labellings

Shape `i` is family `families[i % F]`, member `j = i // F` of it, id `<family>_<jjj>`, with its own seed from
numpy's SeedSequence of (seed, family index, j): a shape's files do not depend on which other shapes were made,
nor on the number of jobs. The split is by shape (so tessellations of a test shape never leak into training):
member j is "test" when j % 8 in (3, 7), "val" when j % 8 == 5, else "train".

Every file is written to a temporary name in the same folder and renamed into place, so a killed run leaves no
partial file; `.npz` archives are written with fixed timestamps and sorted keys, so the same inputs give
byte-identical files. A shape is done when all its example files exist; a resumed run skips done shapes and reuses
a shape's physics file when only its examples are missing.
"""
from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from . import GENERATOR_VERSION
from .impacts import Fractures, ImpactConfig, simulate
from .labelling import Labellings, PieceCloud, label_pieces, tessellate
from usdfrac.modes import fracture_modes, segment
from .shapes import FAMILIES, V1_FAMILIES, Shape, load_mesh, make_shape
from .tetmesh import TetMesh, from_tets, tetrahedralise

log = logging.getLogger(__name__)


class DatasetError(RuntimeError):
    """A dataset folder that cannot be resumed or read (mismatched manifest, unreadable file)."""


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that determines the generated data (stored in manifest.json)."""

    seed: int = 0
    families: tuple[str, ...] = V1_FAMILIES  # dataset v1's ten; the later ones (shapes.FAMILIES) on request
    target_tets: int = 1200
    mode_count: int = 20
    mode_iterations: int = 2
    mode_threshold: float = 0.1
    impacts: ImpactConfig = ImpactConfig()
    tessellations: int = 8
    cells: tuple[int, ...] = (64, 96, 128, 192, 256)
    min_groups: int = 2
    max_groups: int = 20
    meshes: tuple[str, ...] = ()  # closed mesh files: when given, shape i is meshes[i] instead of a family member
    mesh_split: str = "test"  # the split of every mesh file's shape: held out unless a folder is made to train on

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_json(cls, data: dict) -> "GeneratorConfig":
        data = dict(data)
        impacts = {k: tuple(v) if isinstance(v, list) else v for k, v in data.pop("impacts").items()}
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(impacts=ImpactConfig(**impacts), **data)


@dataclass(frozen=True)
class ShapePlan:
    """Which shape index i is: id, family, member j of that family, seed, split and (for a mesh file) its path."""

    index: int
    shape_id: str
    family: str
    member: int
    seed: int
    split: str
    source: str = ""


FAMILIES_INDEX = {name: i for i, name in enumerate(FAMILIES)}  # seeds use this fixed order, not config.families


def split_of(member: int) -> str:
    """The held-out split of a family's member j."""
    return "test" if member % 8 in (3, 7) else "val" if member % 8 == 5 else "train"


def plan(index: int, config: GeneratorConfig) -> ShapePlan:
    if config.meshes:  # real meshes are held out ("test") unless the folder is made for training
        seed = int(np.random.SeedSequence([config.seed, 1000, index]).generate_state(1)[0])
        path = config.meshes[index]
        return ShapePlan(index, f"mesh_{Path(path).stem}", "mesh", index, seed, config.mesh_split, str(path))
    f = index % len(config.families)
    member = index // len(config.families)
    family = config.families[f]
    seed = int(np.random.SeedSequence([config.seed, FAMILIES_INDEX[family], member]).generate_state(1)[0])
    return ShapePlan(index, f"{family}_{member:03d}", family, member, seed, split_of(member))


def build_shape(family: str, seed: int, source: str = "") -> Shape:
    """The shape of a plan or of an example's meta (family, shape_seed, source: a mesh file or a Breaking Bad
    object folder)."""
    if source and Path(source).is_dir():
        from .breakingbad import object_solid

        return Shape(family, {}, object_solid(source)[0])
    return load_mesh(source) if source else make_shape(family, seed)


@dataclass(frozen=True)
class Example:
    """One example: a Voronoi tessellation of a shape with its ground-truth labellings.

    cloud:     the piece arrays and contact graph (usdfrac_training.labelling.PieceCloud)
    labels:    the deduplicated labellings (usdfrac_training.labelling.Labellings)
    meta:      shape_id, family, split, shape_seed, shape_params, tessellation, cells, site_seed,
               generator_version, ... (see README)
    """

    path: Path
    cloud: PieceCloud
    labels: Labellings
    meta: dict = field(default_factory=dict)

    @property
    def shape_id(self) -> str:
        return self.meta["shape_id"]

    @property
    def family(self) -> str:
        return self.meta["family"]

    @property
    def split(self) -> str:
        return self.meta["split"]


@dataclass(frozen=True)
class ShapePhysics:
    """What shapes/<shape_id>.npz holds: the tet mesh, the modes and atoms, and the simulated fractures."""

    mesh: TetMesh
    modes: np.ndarray
    mode_energy: np.ndarray
    atoms: np.ndarray
    fractures: Fractures
    meta: dict


# ------------------------------------------------------------------------------------------------- file I/O


def write_npz(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays (and `meta` as JSON bytes under "meta") atomically and byte-reproducibly."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    items = dict(arrays, meta=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8))
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(items):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(items[name]), allow_pickle=False)
            archive.writestr(info, buffer.getvalue())
    os.replace(tmp, path)


def read_npz(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise DatasetError(f"{path}: unreadable ({error})") from error
    return arrays, json.loads(arrays.pop("meta").tobytes().decode())


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def save_physics(path: Path, physics: ShapePhysics) -> None:
    fr = physics.fractures
    write_npz(path, dict(vertices=physics.mesh.vertices, tets=physics.mesh.tets, modes=physics.modes,
                         mode_energy=physics.mode_energy, atoms=physics.atoms.astype(np.int32),
                         fracture_labels=fr.labels, fracture_source=fr.source, fracture_impact=fr.impact,
                         fracture_multiplicity=fr.multiplicity,
                         **({} if fr.drawn is None else dict(drawn_impacts=fr.drawn,
                                                             drawn_fracture=fr.drawn_fracture))), physics.meta)


def load_physics(path: Path) -> ShapePhysics:
    a, meta = read_npz(path)
    fractures = Fractures(a["fracture_labels"], a["fracture_source"], a["fracture_impact"],
                          a["fracture_multiplicity"], a.get("drawn_impacts"), a.get("drawn_fracture"))
    return ShapePhysics(from_tets(a["vertices"], a["tets"]), a["modes"], a["mode_energy"], a["atoms"].astype(np.int64),
                        fractures, meta)


def with_drawn_impacts(physics: ShapePhysics, config: GeneratorConfig) -> ShapePhysics:
    """`physics` with every impact drawn and the fracture it gave (Fractures.drawn). Shapes made before those were
    kept re-run their impacts, which are deterministic given the shape's seed, on the stored modes and atoms; the
    replay must give the stored fractures."""
    if physics.fractures.drawn is not None:
        return physics
    replay = simulate(physics.mesh, physics.modes, physics.atoms, seed=physics.meta["shape_seed"],
                      config=config.impacts, mode_threshold=config.mode_threshold)
    if not np.array_equal(replay.labels, physics.fractures.labels):
        raise DatasetError(f"{physics.meta['shape_id']}: re-running its impacts does not give the stored fractures")
    return dataclasses.replace(physics, fractures=replay)


def save_example(path: Path, cloud: PieceCloud, labels: Labellings, meta: dict) -> None:
    write_npz(path, dict(centroid=cloud.centroid, volume=cloud.volume, surface_area=cloud.surface_area,
                         cut_area=cloud.cut_area, degree=cloud.degree.astype(np.int32),
                         contact_area_sum=cloud.contact_area_sum, pairs=cloud.pairs.astype(np.int32),
                         contact_area=cloud.contact_area, labels=labels.labels, label_fracture=labels.fracture,
                         label_weight=labels.weight), meta)


def load_example(path: str | Path) -> Example:
    """Read one example file."""
    a, meta = read_npz(Path(path))
    cloud = PieceCloud(a["centroid"], a["volume"], a["surface_area"], a["cut_area"], a["pairs"].astype(np.int64),
                       a["contact_area"])
    return Example(Path(path), cloud, Labellings(a["labels"], a["label_fracture"], a["label_weight"]), meta)


def iter_dataset(folder: str | Path, *, split: str | None = None, family: str | None = None,
                 min_labellings: int = 1) -> Iterator[Example]:
    """The examples of a dataset folder in file-name order, optionally of one split or family, skipping those
    with fewer than `min_labellings` ground-truth labellings."""
    for path in sorted((Path(folder) / "examples").glob("*.npz")):
        example = load_example(path)
        if split is not None and example.split != split or family is not None and example.family != family:
            continue
        if len(example.labels.labels) >= min_labellings:
            yield example


# ---------------------------------------------------------------------------------------------- generation


def simulate_shape(shape: Shape, *, seed: int, config: GeneratorConfig, meta: dict) -> ShapePhysics:
    """Tet mesh, modes, atoms and simulated fractures of one shape."""
    mesh = tetrahedralise(shape.solid, target_tets=config.target_tets)
    modes = fracture_modes(mesh.volume, mesh.pairs, mesh.face_area, mesh.centroid, count=config.mode_count,
                           iterations=config.mode_iterations)
    atoms = segment(modes.values, mesh.pairs, threshold=config.mode_threshold)
    fractures = simulate(mesh, modes.values, atoms, seed=seed, config=config.impacts,
                         mode_threshold=config.mode_threshold)
    meta = dict(meta, tets=len(mesh.tets), atoms=int(atoms.max()) + 1, lp_failures=modes.failures,
                fractures=len(fractures.labels))
    return ShapePhysics(mesh, modes.values, modes.energy, atoms, fractures, meta)


def _example_path(out: Path, shape_id: str, t: int) -> Path:
    return out / "examples" / f"{shape_id}_t{t:02d}.npz"


def generate_shape(out: Path, index: int, config: GeneratorConfig) -> dict:
    """Make (or finish) shape `index` of the dataset in `out`; returns a summary for progress reports."""
    p = plan(index, config)
    start = time.perf_counter()
    shape = build_shape(p.family, p.seed, p.source)
    base = dict(shape_id=p.shape_id, family=p.family, split=p.split, shape_index=index, shape_member=p.member,
                shape_seed=p.seed, shape_params=shape.params,
                landmarks={k: v.tolist() for k, v in shape.landmarks.items()}, generator_version=GENERATOR_VERSION)
    if p.source:
        base["source"] = p.source
    physics_path = out / "shapes" / f"{p.shape_id}.npz"
    if physics_path.exists():
        physics = load_physics(physics_path)
    else:
        physics = simulate_shape(shape, seed=p.seed, config=config, meta=base)
        save_physics(physics_path, physics)
    rng = np.random.default_rng(np.random.SeedSequence([p.seed, 1]))
    cells = rng.choice(np.asarray(config.cells), size=config.tessellations)
    site_seeds = rng.integers(0, 2**31 - 1, size=config.tessellations)
    labellings = 0
    for t in range(config.tessellations):
        path = _example_path(out, p.shape_id, t)
        if path.exists():
            continue
        cloud = tessellate(shape.solid, int(cells[t]), seed=int(site_seeds[t]))
        labels = label_pieces(physics.mesh, physics.fractures.labels, cloud,
                              weights=physics.fractures.multiplicity, min_groups=config.min_groups,
                              max_groups=config.max_groups)
        labellings += len(labels.labels)
        meta = dict(base, tessellation=t, cells=int(cells[t]), site_seed=int(site_seeds[t]),
                    pieces=len(cloud.volume), labellings=len(labels.labels),
                    physical_fractures=len(physics.fractures.labels))
        save_example(path, cloud, labels, meta)
    return dict(shape_id=p.shape_id, labellings=labellings, seconds=time.perf_counter() - start,
                fractures=len(physics.fractures.labels))


def _done(out: Path, index: int, config: GeneratorConfig) -> bool:
    shape_id = plan(index, config).shape_id
    return all(_example_path(out, shape_id, t).exists() for t in range(config.tessellations))


def generate(out: str | Path, shapes: int, *, config: GeneratorConfig = GeneratorConfig(), jobs: int = 1,
             progress: Callable[[int, int, dict], None] | None = None, split: str | None = None) -> int:
    """Generate (or resume) `shapes` shapes (every mesh of `config.meshes` when given) into `out`; returns how
    many shapes were made in this call. With `split`, only the shapes of that split (their files are the same as
    in a full run: a held-out set without the training shapes).

    progress(done, total, summary) is called after each shape.
    """
    out = Path(out)
    for sub in ("shapes", "examples"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for stale in (out / sub).glob(".*.tmp-*"):  # left by a killed run; nothing else writes here now
            stale.unlink()
    manifest = out / "manifest.json"
    if config.meshes:
        shapes = len(config.meshes)
    wanted = dict(generator_version=GENERATOR_VERSION, config=config.to_json())
    if manifest.exists():
        found = json.loads(manifest.read_text())
        # Compared as configurations, so fields added later with defaults still resume older folders.
        if found.get("generator_version") != GENERATOR_VERSION or \
                GeneratorConfig.from_json(found["config"]) != config:
            raise DatasetError(f"{out} was generated with another configuration or generator version; "
                               f"use a new folder (found {found}, wanted {wanted})")
    else:
        _write_json(manifest, wanted)
    wanted_shapes = [i for i in range(shapes) if split is None or plan(i, config).split == split]
    pending = [i for i in wanted_shapes if not _done(out, i, config)]
    shapes = len(wanted_shapes)
    done = shapes - len(pending)
    log.info("%d of %d shapes already done, %d to make", done, shapes, len(pending))
    if jobs <= 1:
        for i in pending:
            summary = generate_shape(out, i, config)
            done += 1
            if progress:
                progress(done, shapes, summary)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(generate_shape, out, i, config) for i in pending]
            for future in as_completed(futures):
                summary = future.result()
                done += 1
                if progress:
                    progress(done, shapes, summary)
    return len(pending)


def ground_truth_diversity(examples: Iterable[Example], *, cap: int | None = None) -> dict[str, dict]:
    """The ground truth's own diversity, per family and "overall": the mean over (example, K) cells with at least
    two distinct labellings of `evaluate.cell_diversity` (1 - mean pairwise ARI, plain and weighted by the
    labellings' impact counts; at most `cap` labellings per cell, default evaluate.DIVERSITY_CAP, drawn
    deterministically from the example's site seed). {group: dict(cells, diversity, weighted, weights)} where
    `weights` says whether any labelling of the group weighs other than 1 (else the weighted mean is the plain
    one's twin and not worth printing)."""
    from .evaluate import DIVERSITY_CAP, diversity_by_k  # evaluate imports this module

    cap = DIVERSITY_CAP if cap is None else cap
    cells: dict[str, list[tuple[float, float]]] = {}
    weighted: dict[str, bool] = {}
    for ex in examples:
        weights = ex.labels.weight
        found = diversity_by_k(ex.labels.labels.astype(np.int64), weights, cap=cap,
                               seed=int(ex.meta.get("site_seed", 0)))
        for group in (ex.family, "overall"):
            cells.setdefault(group, []).extend(found.values())
            weighted[group] = weighted.get(group, False) or bool(len(weights) and np.any(weights != 1))
    out = {}
    for group, values in cells.items():
        v = np.asarray(values, np.float64).reshape(-1, 2)
        out[group] = dict(cells=len(v), diversity=float(v[:, 0].mean()) if len(v) else float("nan"),
                          weighted=float(np.nanmean(v[:, 1])) if len(v) and np.isfinite(v[:, 1]).any()
                          else float("nan"), weights=weighted[group])
    return out


def dataset_stats(folder: str | Path) -> str:
    """A plain-text summary: examples per family and split, the histogram of simulated fragment counts (per
    distinct physical fracture) and of groups per ground-truth labelling (as the pieces carry them), and the
    ground truth's own diversity per family (`ground_truth_diversity`)."""
    from .evaluate import DIVERSITY_CAP

    folder = Path(folder)
    families: dict[str, dict[str, int]] = {}
    groups = np.zeros(0, np.int64)
    labellings = 0
    examples = []
    for path in sorted((folder / "examples").glob("*.npz")):
        ex = load_example(path)
        examples.append(ex)
        row = families.setdefault(ex.family, {"train": 0, "val": 0, "test": 0})
        row[ex.split] += 1
        groups = np.r_[groups, ex.labels.group_counts]
        labellings += len(ex.labels.labels)
    diversity = ground_truth_diversity(examples)
    fragments = np.zeros(0, np.int64)
    for path in sorted((folder / "shapes").glob("*.npz")):
        a, _ = read_npz(path)
        fragments = np.r_[fragments, a["fracture_labels"].max(axis=1).astype(np.int64) + 1]
    lines = [f"{sum(sum(r.values()) for r in families.values())} examples, {labellings} labellings, "
             f"{len(list((folder / 'shapes').glob('*.npz')))} shapes, {len(families)} families",
             "family        train   val  test"]
    lines += [f"{name:12s} {r['train']:6d} {r['val']:5d} {r['test']:5d}" for name, r in sorted(families.items())]

    def histogram(title: str, values: np.ndarray) -> list[str]:
        counts = np.bincount(values, minlength=21)[2:21] if len(values) else np.zeros(19, np.int64)
        top = max(int(counts.max()), 1)
        return [title] + [f"{k:3d} {c:7d} {'#' * round(40 * c / top)}" for k, c in zip(range(2, 21), counts)]

    lines += histogram("fragments per simulated fracture:", fragments)
    lines += histogram("groups per ground-truth labelling (pieces):", groups)
    weights = diversity.get("overall", {}).get("weights", False)
    title = (f"ground-truth diversity (1 - mean pairwise ARI among the distinct labellings of one example and K; "
             f"mean over cells with >= 2 labellings; at most {DIVERSITY_CAP} labellings per cell: a seeded uniform "
             f"draw" + (f", the {DIVERSITY_CAP} heaviest for the impact-weighted one)" if weights else ")") + ":")
    lines += [title, "family        cells  diversity" + ("  weighted by impacts" if weights else "")]
    for name in [*sorted(n for n in diversity if n != "overall"), *(["overall"] if diversity else [])]:
        d = diversity[name]
        lines.append(f"{name:12s} {d['cells']:6d} {d['diversity']:10.3f}"
                     + (f" {d['weighted']:20.3f}" if weights else ""))
    return "\n".join(lines)
