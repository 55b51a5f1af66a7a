"""Stage 6, label: the distance network's training sets, from the enhanced pairs in the store.

Labels are computed pair by pair and kept as `training_labels` artifacts (one per pair:
its whole-frame keypoints, CAHV-labelled on the pair's own camera models), so a rebuild
labels only the pairs it has not seen. A training set (`training_set`) is assembled from
the label artifacts of one rig's pairs without reading an image or a row: its manifest
lists their files, and its key follows from their keys and the labelling config.

A pair's split follows from its scene (the left product id, without its version), so a
re-delivered product stays in its split; where a product was re-delivered, a set holds its
newest pair only. Given synthetic drops' truth folders, each keypoint of a pair whose
frames one of them holds also carries its true point, for evaluation only; the folder
enters the label's key through a digest of its options file, not its path.

`run` is the stage of one drop's pairs (the training-set flow, eval-distances); the
store-wide build (flows/training_set.py `training_sets`) plans, labels and assembles with
the functions below.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from roverpipeline.schemas import ENHANCED, PAIRS, TRAINING_SET, ArtifactRef, Manifest, artifact_key
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import (
    ENHANCE,
    LABELS,
    decode_image,
    pair_rigs,
    pairs_of,
    truth_digest,
)
from rovervision.camera import StereoRig
from rovervision.enhance import CLIP_LIMIT, TILES
from rovervision.training_set import SPLITS, LabelConfig, label_pair, split_of, true_points

STAGE = "training_set"
# 2: assembled from per-pair label artifacts, split by scene; its params name the rig
STAGE_VERSION = 2
LABELS_VERSION = 2  # 2: truth_jump_m, not truth_spread_m
_PAIR_COLUMNS = [
    "pair_id",
    "left_product_id",
    "right_product_id",
    "left_version",
    "right_version",
    "rig_id",
    "left_model",
    "right_model",
    "mission",
    "acquisition_date",
]


class NoPairs(LookupError):
    """Nothing to label: the store holds no pair of the rig asked for, or none that the
    filters keep."""


@dataclass(frozen=True)
class TrainingSetConfig:
    """The core's labelling parameters (in every key), and the rig whose pairs a drop's set
    holds where the drop holds several (None: the drop's one rig)."""

    label: LabelConfig = field(default_factory=LabelConfig)
    rig_id: str | None = None


@dataclass(frozen=True)
class Filters:
    """Which of the store's pairs a build takes: a rig, a mission, and the left image's
    acquisition date between `since` and `until` (ISO dates, both inclusive)."""

    rig_id: str | None = None
    mission: str | None = None
    since: str | None = None
    until: str | None = None

    def keeps(self, row: Mapping) -> bool:
        date = row["acquisition_date"]
        return (
            (self.rig_id is None or row["rig_id"] == self.rig_id)
            and (self.mission is None or row["mission"] == self.mission)
            and (self.since is None or date >= self.since)
            and (self.until is None or date <= self.until)
        )


@dataclass(frozen=True)
class PairPlan:
    """One pair a set will hold: where its images and label artifact are, and its split."""

    pair_id: str
    scene: str  # the left product id, without its version
    split: str
    rig_id: str
    pairs_key: str
    enhanced_key: str
    truth: str | None  # the truth folder holding its frames, if any
    label_key: str
    labelled: bool  # its label artifact was committed when planned

    @classmethod
    def from_dict(cls, data: Mapping) -> PairPlan:
        return cls(**data)


@dataclass(frozen=True)
class Plan:
    """The pairs a build labels or finds labelled, and how many it leaves out, by reason."""

    pairs: list[PairPlan]
    skipped: dict[str, int]
    store_rigs: list[str]  # every rig id the store's pairs carry

    def by_rig(self) -> dict[str, list[PairPlan]]:
        rigs: dict[str, list[PairPlan]] = {}
        for pair in self.pairs:
            rigs.setdefault(pair.rig_id, []).append(pair)
        return dict(sorted(rigs.items()))

    def to_label(self) -> list[list[PairPlan]]:
        """The pairs still to label, grouped by the enhanced artifact holding their images."""
        groups: dict[tuple[str, str], list[PairPlan]] = {}
        for pair in self.pairs:
            if not pair.labelled:
                groups.setdefault((pair.pairs_key, pair.enhanced_key), []).append(pair)
        return list(groups.values())


def label_params(label: LabelConfig, pair_id: str, truth_sha: str | None) -> dict:
    """A label artifact's params: the labelling config, the pair and its truth's digest."""
    return {**asdict(label), "pair_id": pair_id, "truth": truth_sha}


def set_params(label: LabelConfig, rig_id: str) -> dict:
    """A training set's params: the labelling config and the rig all its pairs share."""
    return {"label": asdict(label), "rig_id": rig_id}


def set_key(label: LabelConfig, rig_id: str, label_keys: Iterable[str]) -> str:
    """The key of the set of these label artifacts: it changes with the pairs it holds."""
    return artifact_key(STAGE, STAGE_VERSION, set_params(label, rig_id), sorted(label_keys))


def _pairs_manifests(store: ArtifactStore, keys: Sequence[str] | None) -> list[Manifest]:
    """The pairs artifacts to take, oldest first: those of `keys`, or every one this code
    reads."""
    if keys is not None:
        return [store.manifest("pairs", key) for key in keys]
    rows = store.catalog("pairs").to_pylist()
    rows = [r for r in rows if r["schema_version"] == PAIRS.version]
    rows.sort(key=lambda r: (r["created"], r["key"]))
    return [store.manifest("pairs", r["key"]) for r in rows]


def _core_clahe(row: dict) -> bool:
    """Whether an enhanced artifact's manifest records the core's default CLAHE."""
    params = json.loads(row["params"])
    tiles = (params.get("tiles_x"), params.get("tiles_y"))
    return params.get("clip_limit") == CLIP_LIMIT and tiles == TILES


def _enhanced_of(store: ArtifactStore, pairs: Sequence[Manifest]) -> dict[str, str]:
    """pairs key -> the enhanced artifact of its images: the newest one made with the core's
    default CLAHE where committed, else the newest one this code reads."""
    found: dict[str, list[dict]] = {}
    for row in store.catalog(ENHANCE).to_pylist():
        if row["schema_version"] == ENHANCED.version and len(row["inputs"]) == 1:
            found.setdefault(row["inputs"][0], []).append(row)
    chosen = {}
    for manifest in pairs:
        candidates = found.get(manifest.key, [])
        if candidates:
            default = [r for r in candidates if _core_clahe(r)] or candidates
            chosen[manifest.key] = max(default, key=lambda r: (r["created"], r["key"]))["key"]
    return chosen


def _truth_of(truths: Mapping[str, str], product_id: str) -> str | None:
    """The first truth folder holding the frame of `product_id`."""
    for folder in truths:
        if (Path(folder) / "frames" / f"{product_id}.npz").is_file():
            return folder
    return None


def _both_sides(store: ArtifactStore, enhanced_key: str) -> set[str]:
    """The pairs of an enhanced artifact with both images (one may have been quarantined)."""
    ref = store.ref(ENHANCE, enhanced_key)
    listed = store.read_table(ref, columns=["pair_id", "side"], verify=False).to_pylist()
    sides: dict[str, set[str]] = {}
    for row in listed:
        sides.setdefault(row["pair_id"], set()).add(row["side"])
    return {pair_id for pair_id, seen in sides.items() if len(seen) == 2}


def plan_pairs(
    store: ArtifactStore,
    label: LabelConfig,
    truths: Sequence[str] = (),
    filters: Filters | None = None,
    enhanced: Mapping[str, str] | None = None,
) -> Plan:
    """The pairs of the store (or of the pairs artifacts `enhanced` maps to their enhanced
    artifacts) that a set holds: with camera models and enhanced images, kept by `filters`,
    the newest enhanced pair of each re-delivered scene, and with both images; each with
    its label key and whether that label is committed. Reads no image. A scene whose newest
    delivery lost an image at enhance keeps its newest delivery that has both. NoPairs if
    `filters` names a rig no pair carries."""
    filters = filters or Filters()
    digests = {str(folder): truth_digest(folder) for folder in truths}
    manifests = _pairs_manifests(store, None if enhanced is None else list(enhanced))
    enhanced_keys = dict(enhanced) if enhanced is not None else _enhanced_of(store, manifests)
    skipped: dict[str, int] = {}

    def skip(reason: str) -> None:
        skipped[reason] = skipped.get(reason, 0) + 1

    rows: dict[str, dict] = {}
    for manifest in manifests:
        table = store.read_table(manifest.ref(), columns=_PAIR_COLUMNS).to_pylist()
        for row in table:
            rows.setdefault(row["pair_id"], {**row, "pairs_key": manifest.key})
    store_rigs = sorted({r["rig_id"] for r in rows.values() if r["rig_id"]})
    if filters.rig_id is not None and filters.rig_id not in store_rigs:
        raise NoPairs(
            f"{store.uri}: no pair of rig {filters.rig_id}; its pairs' rigs: "
            f"{', '.join(store_rigs) or 'none'}"
        )
    scenes: dict[tuple[str, str], list[dict]] = {}
    for row in rows.values():
        if not Filters(None, filters.mission, filters.since, filters.until).keeps(row):
            continue
        if not (row["rig_id"] and row["left_model"] and row["right_model"]):
            skip("no_camera_models")
            continue
        if not filters.keeps(row):
            continue
        if row["pairs_key"] not in enhanced_keys:
            skip("not_enhanced")
            continue
        scenes.setdefault((row["left_product_id"], row["right_product_id"]), []).append(row)
    complete: dict[str, set[str]] = {}

    def usable(pair: PairPlan) -> bool:
        """Labelled already, or both of its images enhanced (one may have been quarantined)."""
        if pair.labelled:
            return True
        if pair.enhanced_key not in complete:
            complete[pair.enhanced_key] = _both_sides(store, pair.enhanced_key)
        return pair.pair_id in complete[pair.enhanced_key]

    pairs = []
    for versions in scenes.values():
        # the newest delivery of the scene with both images; an older one where it has not
        versions.sort(key=lambda r: (r["left_version"], r["right_version"]), reverse=True)
        for index, row in enumerate(versions):
            pair = _plan(store, label, row, enhanced_keys[row["pairs_key"]], digests)
            if usable(pair):
                pairs.append(pair)
                for _ in versions[index + 1 :]:
                    skip("superseded")
                break
            skip("one_image")
    pairs.sort(key=lambda pair: pair.pair_id)
    return Plan(pairs, skipped, store_rigs)


def _plan(
    store: ArtifactStore,
    label: LabelConfig,
    row: dict,
    enhanced_key: str,
    digests: Mapping[str, str],
) -> PairPlan:
    """A pair of the store as a set holds it: its split, truth and label key."""
    truth = _truth_of(digests, row["left_product_id"])
    params = label_params(label, row["pair_id"], digests[truth] if truth else None)
    key = artifact_key(LABELS, LABELS_VERSION, params, [row["pairs_key"], enhanced_key])
    return PairPlan(
        pair_id=row["pair_id"],
        scene=row["left_product_id"],
        split=split_of(row["left_product_id"]),
        rig_id=row["rig_id"],
        pairs_key=row["pairs_key"],
        enhanced_key=enhanced_key,
        truth=truth,
        label_key=key,
        labelled=store.exists(LABELS, key),
    )


def _truth_range(truth: str | None, product_id: str) -> np.ndarray | None:
    if truth is None:
        return None
    with np.load(Path(truth) / "frames" / f"{product_id}.npz", allow_pickle=False) as arrays:
        return arrays["range"]


def _rows(images: list[dict], rig: StereoRig, pair: PairPlan, conf: LabelConfig) -> list[dict]:
    left, right = (decode_image(image) for image in images)
    labelled = label_pair(left, right, rig, conf)
    n = len(labelled.xyz)
    ranges = np.linalg.norm(labelled.xyz - rig.left.center, axis=1)
    truth_range = _truth_range(pair.truth, images[0]["product_id"])
    if truth_range is not None:
        true_xyz, jump = true_points(labelled.px_left, truth_range, rig)
    else:
        true_xyz, jump = np.full((n, 3), np.nan), np.full(n, np.nan)
    where = {name: images[0][name] for name in IMAGE_PARTITIONS}
    columns = {
        "x_left": labelled.px_left[:, 0],
        "y_left": labelled.px_left[:, 1],
        "x_right": labelled.px_right[:, 0],
        "y_right": labelled.px_right[:, 1],
        "x_m": labelled.xyz[:, 0],
        "y_m": labelled.xyz[:, 1],
        "z_m": labelled.xyz[:, 2],
        "range_m": ranges,
        "miss_m": labelled.miss_m,
        "truth_x_m": true_xyz[:, 0],
        "truth_y_m": true_xyz[:, 1],
        "truth_z_m": true_xyz[:, 2],
        "truth_jump_m": jump,
    }
    rows = []
    for k in range(n):
        row = {name: float(values[k]) for name, values in columns.items()}
        for name in ("truth_x_m", "truth_y_m", "truth_z_m", "truth_jump_m"):
            if np.isnan(row[name]):
                row[name] = None
        rows.append(
            {"pair_id": pair.pair_id, "split": pair.split, "rig_id": pair.rig_id, **row, **where}
        )
    return rows


def label_group(
    store: ArtifactStore,
    label: LabelConfig,
    group: Sequence[PairPlan],
    progress: Progress | None = None,
) -> int:
    """Label the pairs of `group` (all of one enhanced artifact) whose label artifact is not
    committed, one artifact per pair; returns how many were labelled now. Reads the enhanced
    artifact's chunks only until the last of them is labelled."""
    todo = {p.pair_id: p for p in group if not store.exists(LABELS, p.label_key)}
    if not todo:
        return 0
    first = next(iter(todo.values()))
    rigs = pair_rigs(store, store.ref("pairs", first.pairs_key))
    enhanced = store.ref(ENHANCE, first.enhanced_key)
    done, total = 0, len(todo)
    for images in pairs_of(store, enhanced):
        pair = todo.pop(images[0]["pair_id"], None)
        if pair is None or len(images) != 2:
            continue
        rows = _rows(images, rigs[pair.pair_id], pair, label)
        truth_sha = truth_digest(pair.truth)
        with store.writer(
            LABELS,
            TRAINING_SET,
            stage_version=LABELS_VERSION,
            params=label_params(label, pair.pair_id, truth_sha),
            inputs=[pair.pairs_key, pair.enhanced_key],
            partition_by=IMAGE_PARTITIONS,
        ) as out:
            if out.key != pair.label_key:
                raise RuntimeError(
                    f"label of {pair.pair_id}: keyed {out.key}, planned {pair.label_key}"
                )
            out.write(pa.Table.from_pylist(rows, schema=TRAINING_SET.schema))
        done += 1
        if progress:
            progress(done, total)
        if not todo:
            break
    if todo:
        raise RuntimeError(
            f"enhanced artifact {first.enhanced_key} lacks the images of {', '.join(sorted(todo))}"
        )
    return done


def _manifests(store: ArtifactStore, stage: str, keys: Sequence[str]) -> list[Manifest]:
    """Manifests read side by side (each is a small file; on S3 a round trip each)."""
    if len(keys) <= 1:
        return [store.manifest(stage, key) for key in keys]
    with ThreadPoolExecutor(max_workers=min(16, len(keys))) as pool:
        return list(pool.map(lambda key: store.manifest(stage, key), keys))


def _set_rig_ids(store: ArtifactStore, manifest: Manifest) -> set[str]:
    """The rigs a training set holds: named in its params, or (sets of stage version 1)
    read from its rows."""
    params = json.loads(manifest.params)
    if manifest.stage_version >= 2 and params.get("rig_id"):
        return {params["rig_id"]}
    table = store.read_table(manifest.ref(), columns=["rig_id"], verify=False)
    return {rig for rig in table.column("rig_id").to_pylist() if rig}


def sets_by_rig(store: ArtifactStore) -> dict[str, Manifest]:
    """rig id -> the newest training set holding its pairs."""
    newest: dict[str, Manifest] = {}
    for row in store.catalog(STAGE).to_pylist():
        manifest = store.manifest(STAGE, row["key"])
        for rig in _set_rig_ids(store, manifest):
            if rig not in newest or (manifest.created, manifest.key) > (
                newest[rig].created,
                newest[rig].key,
            ):
                newest[rig] = manifest
    return newest


def _previous_set(store: ArtifactStore, rig_id: str) -> Manifest | None:
    """The newest assembled set of `rig_id` (stage version 2 on), if any."""
    sets = [
        store.manifest(STAGE, row["key"])
        for row in store.catalog(STAGE).to_pylist()
        if row["stage_version"] >= 2 and json.loads(row["params"]).get("rig_id") == rig_id
    ]
    return max(sets, key=lambda m: (m.created, m.key), default=None)


def assemble_set(
    store: ArtifactStore, label: LabelConfig, rig_id: str, pairs: Sequence[PairPlan]
) -> dict:
    """The training set of one rig's labelled `pairs`: its manifest lists their label
    artifacts' files (no image or row is read). Returns its ref, the previous set of the rig
    and the pairs and keypoints per split, with how many pairs that previous set lacked."""
    if any(pair.rig_id != rig_id for pair in pairs):
        raise ValueError(f"the training set of rig {rig_id} was given pairs of other rigs")
    pairs = sorted(pairs, key=lambda p: p.pair_id)
    labels = _manifests(store, LABELS, [p.label_key for p in pairs])
    previous = _previous_set(store, rig_id)
    before_keys: set[str] = set()
    before_pairs: set[str] = set()
    if previous is not None:
        before_keys = set(previous.inputs)
        table = store.read_table(previous.ref(), columns=["pair_id"], verify=False)
        before_pairs = set(table.column("pair_id").to_pylist())
    with store.writer(
        STAGE,
        TRAINING_SET,
        stage_version=STAGE_VERSION,
        params=set_params(label, rig_id),
        inputs=sorted(p.label_key for p in pairs),
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        reused = out.committed
        for manifest in labels:
            out.adopt(manifest.files)
    splits = _empty_splits()
    for pair, manifest in zip(pairs, labels, strict=True):
        entry = splits[pair.split]
        entry["pairs"] += 1
        entry["keypoints"] += manifest.rows
        new = pair.label_key not in before_keys and pair.pair_id not in before_pairs
        entry["new_pairs"] += int(new)
    return {
        "training_set": out.ref.to_dict(),
        "previous": previous.key if previous is not None else None,
        "reused": reused,
        **_totals(splits.values()),
        "splits": splits,
    }


def _empty_splits() -> dict[str, dict[str, int]]:
    """Pairs, keypoints and new pairs of every split, at zero (an empty split is shown)."""
    return {name: {"pairs": 0, "keypoints": 0, "new_pairs": 0} for name, _ in SPLITS}


def _totals(parts: Iterable[Mapping[str, int]]) -> dict[str, int]:
    parts = list(parts)
    return {name: sum(p[name] for p in parts) for name in ("pairs", "keypoints", "new_pairs")}


def summarize(sets: Mapping[str, dict], labelled: int, skipped: Mapping[str, int]) -> dict:
    """The build's totals (pairs, keypoints, new pairs), per split over all rigs, and each
    rig's set below them."""
    splits = _empty_splits()
    for built in sets.values():
        for name, counts in built["splits"].items():
            for field_name, value in counts.items():
                splits[name][field_name] += value
    return {
        **_totals(splits.values()),
        "splits": splits,
        "rigs": dict(sorted(sets.items())),
        "labelled": labelled,
        "skipped": dict(sorted(skipped.items())),
    }


def build_sets(
    store: ArtifactStore,
    label: LabelConfig,
    truths: Sequence[str] = (),
    filters: Filters | None = None,
    enhanced: Mapping[str, str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Plan, label what is new and assemble one set per rig, in this process (the flow runs
    the same steps as Prefect tasks); returns `summarize`'s summary. NoPairs where no pair
    is left to hold."""
    plan = plan_pairs(store, label, truths, filters, enhanced)
    if not plan.pairs:
        raise NoPairs(f"{store.uri}: no pair to label ({why_no_pairs(plan, filters)})")
    labelled = sum(label_group(store, label, group, progress) for group in plan.to_label())
    sets = {rig: assemble_set(store, label, rig, pairs) for rig, pairs in plan.by_rig().items()}
    return summarize(sets, labelled, plan.skipped)


def why_no_pairs(plan: Plan, filters: Filters | None) -> str:
    """Why a plan holds no pair, for the one-line error."""
    if plan.skipped:
        left_out = ", ".join(f"{n} {reason}" for reason, n in sorted(plan.skipped.items()))
        return f"left out: {left_out}"
    if filters is not None and filters != Filters():
        return "none matches the filters"
    return "it holds no pairs; ingest and enhance a drop first"


# The stage of one drop's pairs: its set, built from the same label artifacts.


def _drop_plan(conf: TrainingSetConfig, inputs: Inputs, store: ArtifactStore) -> Plan:
    truth = inputs.get("truth")
    plan = plan_pairs(
        store,
        conf.label,
        [truth] if truth else [],
        Filters(rig_id=conf.rig_id),
        {inputs["pairs"].key: inputs["enhanced"].key},
    )
    rigs = plan.by_rig()
    if not rigs:
        raise NoPairs(f"pairs {inputs['pairs'].key}: no pair to label ({why_no_pairs(plan, None)})")
    if len(rigs) > 1:
        raise ValueError(
            f"pairs {inputs['pairs'].key} hold {len(rigs)} rigs ({', '.join(rigs)}); "
            "a set holds one: give the config's rig_id"
        )
    return plan


def key(conf: TrainingSetConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The drop's set's key: the labelling config, and its pairs' label keys (which hold
    the pairs, enhanced images and truth digests)."""
    plan = _drop_plan(conf, inputs, store)
    ((rig_id, pairs),) = plan.by_rig().items()
    return set_key(conf.label, rig_id, [p.label_key for p in pairs])


def run(
    conf: TrainingSetConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """The training set of the enhanced pairs of a drop (`inputs["truth"]`: a synthetic
    drop's truth folder, or None), labelling only the pairs not labelled before; returns at
    once if that set is committed (its label artifacts are, then, too)."""
    if store.exists(STAGE, output_key):
        ref = store.ref(STAGE, output_key)
        return StageResult(
            {"training_set": ref}, {"keypoints": ref.rows, "pairs_labelled": 0}, True
        )
    plan = _drop_plan(conf, inputs, store)
    labelled = sum(label_group(store, conf.label, group, progress) for group in plan.to_label())
    ((rig_id, pairs),) = plan.by_rig().items()
    built = assemble_set(store, conf.label, rig_id, pairs)
    ref = ArtifactRef.from_dict(built["training_set"])
    counts = {"keypoints": ref.rows, "pairs_labelled": labelled}
    return StageResult({"training_set": ref}, counts, built["reused"] and not labelled)


stage = Stage(STAGE, TrainingSetConfig, ("pairs", "enhanced", "truth"), run, key)
