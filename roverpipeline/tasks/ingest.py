"""Stage 1, ingest: read a drop, check every product, record products and stereo pairs.

One run reads one drop. Its two artifacts (`products`, `pairs`) are keyed by the stage
config and the drop's listing digest, so re-running a drop finds them committed and does
nothing; a later drop is checked against everything ingested before it: products already
known with the same bytes are skipped, known ids with other bytes become a new version (the
old one stays), and new images pair with earlier unpaired ones. Every refusal is one
quarantine row, written under the run's key (so a re-run after a crash rewrites, never
duplicates, it).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from functools import partial

import pyarrow as pa

from roverpipeline.schemas import (
    DROP_FILES,
    PAIRS,
    PRODUCTS,
    QUARANTINE,
    QuarantineEntry,
    artifact_key,
    entries_to_table,
)
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore, lease
from roverpipeline.storage.drops import Drop, is_utf8, open_drop, shown
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.workers import ordered_map
from rovervision.archive import accounting, pds4_ch3
from rovervision.archive.accounting import stem
from rovervision.archive.pairing import DEFAULT_WINDOW_S, make_pairs
from rovervision.archive.readers import is_image, label_paths, read_product
from rovervision.archive.records import (
    QUARANTINE_CODES,
    NotAProduct,
    ProductError,
    ProductRecord,
)
from rovervision.camera import CameraModel, StereoRig, format_model, parse_model

STAGE = "ingest"
# 2: pairs carry their camera models; 3: CPU-independent rig and model ids; 4: one products row
# per product id, links out of the drop refused; 5: products keep their label's camera model;
# 6: products keep their frame geometry, and a left pairs only with a right of its frame
STAGE_VERSION = 6
CHUNK_PRODUCTS = 64


@dataclass(frozen=True)
class IngestConfig:
    """Ingest parameters (the artifact key), and the threads reading and checking labels
    side by side (not in the key: they change how fast, not what)."""

    pair_window_s: float = DEFAULT_WINDOW_S
    threads: int = 2


class _RecordingFiles:
    """The drop, remembering the bytes of what a reader read (to hash them once)."""

    def __init__(self, drop: Drop) -> None:
        self._drop = drop
        self.read_bytes: dict[str, bytes] = {}

    def exists(self, path: str) -> bool:
        return self._drop.exists(path)

    def size(self, path: str) -> int:
        return self._drop.size(path)

    def read(self, path: str) -> bytes:
        if path not in self.read_bytes:
            self.read_bytes[path] = self._drop.read(path)
        return self.read_bytes[path]


def _params(conf: IngestConfig, drop: Drop) -> dict:
    params = asdict(conf)
    del params["threads"]
    return {**params, "drop": drop.digest}


def key(conf: IngestConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The products artifact key of ingesting the drop (its listing's digest) with `conf`."""
    return artifact_key("products", STAGE_VERSION, _params(conf, open_drop(inputs["drop"])), [])


def _model_id(record: ProductRecord, rig_id: str | None) -> str | None:
    """The drop's rig id, or for a label with its own model the sha256 of that model."""
    if record.model is None:
        return rig_id
    text = format_model(record.model, units="m", header=False, derived=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _history(store: ArtifactStore, own_keys: set[str]) -> tuple[list[dict], dict[str, set[str]]]:
    """Products ingested by earlier runs (latest version of each id), and each paired id's
    partners; `own_keys` are this run's artifacts, which a crash may have left committed."""
    products: dict[str, dict] = {}
    partners: dict[str, set[str]] = {}
    for stage in ("products", "pairs"):
        for manifest in store.catalog(stage).to_pylist():
            if manifest["key"] in own_keys:
                continue
            for row in store.read_table(store.ref(stage, manifest["key"])).to_pylist():
                if stage == "pairs":
                    left, right = row["left_product_id"], row["right_product_id"]
                    partners.setdefault(left, set()).add(right)
                    partners.setdefault(right, set()).add(left)
                elif (
                    row["product_id"] not in products
                    or row["version"] > products[row["product_id"]]["version"]
                ):
                    products[row["product_id"]] = row
    return list(products.values()), partners


def _record_from_row(row: dict) -> ProductRecord:
    """The record of an earlier drop's product, with its label's camera model and frame
    geometry (so it pairs with its own frame's partner)."""
    model, rect = row["camera_model"], row["subframe_rect"]
    return ProductRecord(
        product_id=row["product_id"],
        lid=row["lid"],
        mission=row["mission"],
        instrument=row["instrument"],
        camera=row["camera"],
        processing=row["processing"],
        start_time=row["start_time"],
        station=row["station"],
        mobility_id=row["mobility_id"],
        width=row["width"],
        height=row["height"],
        bit_depth=row["bit_depth"],
        gain=row["gain"],
        integration_ms=row["integration_ms"],
        roll_deg=row["roll_deg"],
        pitch_deg=row["pitch_deg"],
        image_path=row["source_uri"],
        label_path=row["label_uri"],
        model=parse_model(model, units="m", source=row["label_uri"]) if model else None,
        subframe_rect=tuple(rect) if rect is not None else None,
        scale_factor=row["scale_factor"],
        sample_type=row["sample_type"],
    )


def _product_row(
    record: ProductRecord,
    drop: Drop,
    shas: tuple[str, str],
    rig_id: str | None,
    version: int,
    status: str,
) -> dict:
    return {
        "product_id": record.product_id,
        "lid": record.lid,
        "drop_id": drop.digest[:16],
        "source_uri": drop.uri_of(record.image_path),
        "label_uri": drop.uri_of(record.label_path),
        "sha256_image": shas[0],
        "sha256_label": shas[1],
        "camera": record.camera,
        "processing": record.processing,
        "start_time": record.start_time,
        "station": record.station,
        "mobility_id": record.mobility_id,
        "width": record.width,
        "height": record.height,
        "bit_depth": record.bit_depth,
        "rig_id": rig_id,
        "gain": record.gain,
        "integration_ms": record.integration_ms,
        "roll_deg": record.roll_deg,
        "pitch_deg": record.pitch_deg,
        "status": status,
        "version": version,
        "camera_model": _model_text(record.model) if record.model else None,
        "subframe_rect": record.subframe_rect,
        "scale_factor": record.scale_factor,
        "sample_type": record.sample_type,
        "mission": record.mission,
        "instrument": record.instrument,
        "acquisition_date": record.start_time.date().isoformat(),
    }


@dataclass(frozen=True)
class _Reading:
    """A label read into a checked record: its hashes (image, label) and every file it read."""

    record: ProductRecord
    shas: tuple[str, str]
    files: frozenset[str]


class _Outcomes:
    """What a run refused (its quarantine rows, each refused file's code), ignored (each
    file's reason), and the images and label stems some label accounts for."""

    def __init__(self, drop: Drop) -> None:
        self.drop = drop
        self.entries: list[QuarantineEntry] = []
        self.refused: dict[str, str] = {}
        self.ignored: dict[str, str] = {}
        self.claimed: set[str] = set()

    def refuse(self, path: str, error: ProductError, files: Iterable[str] = ()) -> None:
        """One quarantine row for `path`; it and `files` are refused with its code."""
        message = shown(error.message)  # it may name a file whose name is not UTF-8
        self.entries.append(QuarantineEntry(self.drop.uri_of(path), STAGE, error.code, message))
        self.refused.update(dict.fromkeys((path, *files), error.code))


def _read_label(
    drop: Drop,
    models: dict[str, CameraModel],
    problems: dict[str, ProductError],
    label_path: str,
) -> tuple[ProductRecord, tuple[str, str], frozenset[str]] | NotAProduct | ProductError:
    """One label read and checked (its image decoded), its files hashed: (record, shas,
    files read), or why it is no product or is refused. Several run side by side: decoding
    an image lets go of the GIL, and nothing here writes what another reads."""
    files = _RecordingFiles(drop)
    try:
        record = read_product(label_path, files, models, problems)
    except (NotAProduct, ProductError) as outcome:
        return outcome
    read = frozenset({record.image_path, record.label_path, *files.read_bytes})
    shas = tuple(
        hashlib.sha256(files.read(p)).hexdigest() for p in (record.image_path, record.label_path)
    )
    return record, shas, read


def _read_labels(
    drop: Drop,
    models: dict[str, CameraModel],
    problems: dict[str, ProductError],
    outcomes: _Outcomes,
    progress: Progress | None,
    threads: int = 1,
) -> list[_Reading]:
    """Every label of the drop read and checked, `threads` at a time, in path order; what
    is refused or no product goes to `outcomes`."""
    labels = label_paths(drop.listing)
    readings = []
    found = ordered_map(partial(_read_label, drop, models, problems), labels, threads)
    for index, (label_path, outcome) in enumerate(zip(labels, found)):
        if progress:
            progress(index + 1, len(labels))
        if isinstance(outcome, NotAProduct):
            outcomes.ignored[label_path] = outcome.reason
            continue
        if isinstance(outcome, ProductError):
            outcomes.claimed.add(stem(label_path))
            outcomes.refuse(label_path, outcome)
            continue
        record, shas, read = outcome
        outcomes.claimed.update((stem(label_path), record.image_path))
        if not (is_utf8(record.image_path) and is_utf8(record.label_path)):
            outcomes.refuse(label_path, _undecodable(record), read)
            continue
        readings.append(_Reading(record, shas, read))
    return readings


def _undecodable(record: ProductRecord) -> ProductError:
    """The refusal of a product whose image or label name is not UTF-8: the products table
    names its files for later stages to read, and a table holds only UTF-8."""
    names = dict.fromkeys(
        shown(p) for p in (record.label_path, record.image_path) if not is_utf8(p)
    )
    return ProductError(
        "undecodable_name",
        f"{shown(record.label_path)}: product {record.product_id}: the name of "
        f"{' and '.join(names)} is not UTF-8 (its bytes shown as \\xNN): rename it to ingest it",
    )


def _one_per_product(readings: list[_Reading], outcomes: _Outcomes) -> list[_Reading]:
    """One reading per product id. Copies with the same bytes (a copy or link in a second
    folder) keep the first by label path, the rest of their files ignored as duplicates;
    copies that differ are all refused, as no copy can be told to be the right one."""
    by_id: dict[str, list[_Reading]] = {}
    for reading in readings:
        by_id.setdefault(reading.record.product_id, []).append(reading)
    kept = []
    for first, *others in by_id.values():
        if all(other.shas == first.shas for other in others):
            kept.append(first)
            for other in others:
                duplicates = other.files - first.files
                outcomes.ignored.update(dict.fromkeys(duplicates, accounting.DUPLICATE_PRODUCT))
        else:
            _refuse_conflicting_copies([first, *others], outcomes)
    return kept


def _refuse_conflicting_copies(copies: list[_Reading], outcomes: _Outcomes) -> None:
    """One quarantine row per copy, naming the others, so the user can tell which is right."""
    labels = [copy.record.label_path for copy in copies]
    for copy in copies:
        label, product_id = copy.record.label_path, copy.record.product_id
        also = ", ".join(other for other in labels if other != label)
        message = (
            f"{label}: product {product_id} also comes as {also} with other bytes; "
            "no copy is ingested"
        )
        outcomes.refuse(label, ProductError("conflicting_copies", message), copy.files)


def _refuse_unlabelled_images(drop: Drop, outcomes: _Outcomes) -> None:
    """An image no label describes is refused; the image of a refused label shares its code."""
    refused_stems = {stem(label): code for label, code in outcomes.refused.items()}
    for path in sorted(drop.listing):
        if not is_image(path):
            continue
        if path not in outcomes.claimed and stem(path) not in outcomes.claimed:
            error = ProductError("missing_file", f"{path}: no label describes this image")
            outcomes.refuse(path, error)
        elif stem(path) in refused_stems and path not in outcomes.refused:
            outcomes.refused[path] = refused_stems[stem(path)]


def _account_left_out(drop: Drop, outcomes: _Outcomes) -> None:
    """What the listing left out (links, pipes), refused or ignored by the listing's reason."""
    for path, (code, message) in drop.left_out.items():
        if code in QUARANTINE_CODES:
            outcomes.refuse(path, ProductError(code, message))
        else:
            outcomes.ignored[path] = NotAProduct(code, message).reason  # a known reason


def run(
    conf: IngestConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Ingest the drop (`inputs["drop"]`, a URI) into `store`; returns at once if it is done."""
    drop = open_drop(inputs["drop"])
    params = _params(conf, drop)
    products_key = output_key
    pairs_key = artifact_key("pairs", STAGE_VERSION, params, [products_key])
    quarantine_path = f"quarantine/{STAGE}/{products_key}.parquet"
    if store.exists("products", products_key) and store.exists("pairs", pairs_key):
        return _summary(store, products_key, pairs_key, quarantine_path, reused=True)

    models, problems = pds4_ch3.read_rig(drop, list(drop.listing))
    outcomes = _Outcomes(drop)
    read = _read_labels(drop, models, problems, outcomes, progress, conf.threads)
    readings = _one_per_product(read, outcomes)
    # which products are new depends on what the store holds: one ingest at a time reads the
    # history and commits, or two drops holding the same products would both record them
    with lease.hold(store, STAGE):
        if store.exists("products", products_key) and store.exists("pairs", pairs_key):
            # a run of the same drop committed while this one waited
            return _summary(store, products_key, pairs_key, quarantine_path, reused=True)
        _record(conf, drop, store, models, readings, outcomes, params, products_key)
    return _summary(store, products_key, pairs_key, quarantine_path, reused=False)


def _record(
    conf: IngestConfig,
    drop: Drop,
    store: ArtifactStore,
    models: dict[str, CameraModel],
    readings: list[_Reading],
    outcomes: _Outcomes,
    params: dict,
    products_key: str,
) -> None:
    """Record the drop's readings against the store's history: products, pairs, the
    quarantine and the drop's accounts."""
    quarantine_path = f"quarantine/{STAGE}/{products_key}.parquet"
    rig_id = StereoRig(models["left"], models["right"]).rig_id if len(models) == 2 else None
    pairs_key = artifact_key("pairs", STAGE_VERSION, params, [products_key])
    earlier, partners = _history(store, {products_key, pairs_key})
    known = {row["product_id"]: row for row in earlier}
    rows: list[dict] = []
    new_records: list[ProductRecord] = []
    ingested: set[str] = set()  # files of products recorded now
    unchanged: set[str] = set()  # files of products delivered before, unchanged
    for reading in readings:
        record, shas = reading.record, reading.shas
        previous = known.get(record.product_id)
        if previous is not None and (previous["sha256_image"], previous["sha256_label"]) == shas:
            unchanged |= reading.files  # delivered before, unchanged
            continue
        ingested |= reading.files
        version = 1 if previous is None else previous["version"] + 1
        status = "new" if previous is None else "redelivered"
        rows.append(_product_row(record, drop, shas, _model_id(record, rig_id), version, status))
        new_records.append(record)
    _refuse_unlabelled_images(drop, outcomes)
    _account_left_out(drop, outcomes)
    accounts = accounting.account(
        [*drop.listing, *drop.left_out], ingested, unchanged, outcomes.refused, outcomes.ignored
    )
    entries = outcomes.entries

    versions = {row["product_id"]: row["version"] for row in rows}
    # earlier products that can pair now: the unpaired, and the partners of re-delivered ones
    wanted = {p for pid in versions for p in partners.get(pid, ())}
    earlier_pool = [
        _record_from_row(r)
        for r in earlier
        if r["product_id"] not in versions
        and (r["product_id"] not in partners or r["product_id"] in wanted)
    ]
    for r in earlier:
        versions.setdefault(r["product_id"], r["version"])
    pairs, unpaired = make_pairs(new_records + earlier_pool, conf.pair_window_s)
    new_ids = {r.product_id for r in new_records}
    drop_rig = {
        "rig_id": rig_id,
        "left": models.get("left"),
        "right": models.get("right"),
        "rig_of": {r["product_id"]: r["rig_id"] for r in earlier}
        | {r["product_id"]: r["rig_id"] for r in rows},
    }
    pair_rows = [
        _pair_row(p, versions, drop_rig)
        for p in pairs
        if {p.left.product_id, p.right.product_id} & new_ids
    ]
    for record, error in unpaired:
        if record.product_id in new_ids:
            entries.append(
                QuarantineEntry(drop.uri_of(record.image_path), "pair", error.code, error.message)
            )

    if entries:
        _write_quarantine(store, quarantine_path, entries)
    store.put_file(_files_path(products_key), _files_table(drop, accounts), DROP_FILES)
    with store.writer(
        "pairs",
        PAIRS,
        stage_version=STAGE_VERSION,
        params=params,
        inputs=[products_key],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        if not out.committed:
            out.write(_table(pair_rows, PAIRS))
    with store.writer(
        "products",
        PRODUCTS,
        stage_version=STAGE_VERSION,
        params=params,
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        if not out.committed:
            for start in range(0, len(rows), CHUNK_PRODUCTS):
                out.write(_table(rows[start : start + CHUNK_PRODUCTS], PRODUCTS))
            if not rows:
                out.write(_table([], PRODUCTS))


def _side_model(record: ProductRecord, side: str, drop_rig: dict) -> CameraModel | None:
    """A product's camera model: its label's own, or the drop's calibration for its camera
    when the product was recorded with this drop's rig."""
    if record.model is not None:
        return record.model
    if drop_rig["rig_of"].get(record.product_id) == drop_rig["rig_id"]:
        return drop_rig[side]
    return None


def _pair_row(pair, versions: dict[str, int], drop_rig: dict) -> dict:
    left, right = pair.left, pair.right
    left_v, right_v = versions[left.product_id], versions[right.product_id]
    models = (_side_model(left, "left", drop_rig), _side_model(right, "right", drop_rig))
    return {
        "pair_id": f"{left.product_id}.v{left_v}+{right.product_id}.v{right_v}",
        "left_product_id": left.product_id,
        "right_product_id": right.product_id,
        "left_version": left_v,
        "right_version": right_v,
        "left_time": left.start_time,
        "right_time": right.start_time,
        "delay_s": pair.delay_s,
        "mobility_id": left.mobility_id,
        "station": left.station,
        "processing": left.processing,
        "rig_id": StereoRig(left.model, right.model).rig_id
        if left.model and right.model
        else drop_rig["rig_id"],
        "left_model": _model_text(models[0]) if models[0] else None,
        "right_model": _model_text(models[1]) if models[1] else None,
        "mission": left.mission,
        "instrument": left.instrument,
        "acquisition_date": left.start_time.date().isoformat(),
    }


def _model_text(model: CameraModel) -> str:
    """A model as the products and pairs tables hold it: JPL text in metres."""
    return format_model(model, units="m", header=False)


def _table(rows: list[dict], spec) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=spec.schema)


def _write_quarantine(store: ArtifactStore, path: str, entries: list[QuarantineEntry]) -> None:
    store.put_file(path, entries_to_table(entries), QUARANTINE)


def _files_path(products_key: str) -> str:
    return f"drop_files/{STAGE}/{products_key}.parquet"


def _files_table(drop: Drop, accounts: dict[str, tuple[str, str]]) -> pa.Table:
    rows = [
        {"path": drop.uri_of(path), "outcome": outcome, "reason": reason}
        for path, (outcome, reason) in sorted(accounts.items())
    ]
    return pa.Table.from_pylist(rows, schema=DROP_FILES.schema)


def _summary(
    store: ArtifactStore, products_key: str, pairs_key: str, quarantine_path: str, *, reused: bool
) -> StageResult:
    products = store.ref("products", products_key)
    pairs = store.ref("pairs", pairs_key)
    counts: dict[str, int] = {}
    table = store.read_table(products, columns=["status"]).column("status").to_pylist()
    for status in ("new", "redelivered"):
        counts[f"products_{status}"] = table.count(status)
    counts["pairs"] = pairs.rows
    if store.file_exists(_files_path(products_key)):
        files = store.read_file(_files_path(products_key), DROP_FILES.name).to_pylist()
        counts |= accounting.counts({r["path"]: (r["outcome"], r["reason"]) for r in files})
        counts["products_known"] = len(
            {stem(r["path"]) for r in files if r["outcome"] == accounting.KNOWN}
        )
    if store.file_exists(quarantine_path):
        for code in store.read_file(quarantine_path, QUARANTINE.name).column("code").to_pylist():
            counts[f"quarantined_{code}"] = counts.get(f"quarantined_{code}", 0) + 1
    return StageResult({"products": products, "pairs": pairs}, counts, reused)


stage = Stage(STAGE, IngestConfig, ("drop",), run, key, artifact="products")
