"""Accuracy of MT-PCR weights against the classical pipelines, on the held-out *test* scans of the fixed split.

Data (the headline): the ``"test"`` scans of ``benchmarks/real_scans.json`` (``_scans.load_split("test")``:
armadillo, building and haystack_rock today; in no training and no validation pairs), each in its own unit
(centred) and at its own registration voxel. Pairs are cut by :class:`pcreg.data.ScanPairs` exactly as the
training pairs of ``scripts/train_shipped_model.py``: resampled at the scan's voxel (which each pair carries in
``extras["voxel_size"]``), noise 0.2 voxels, crops; ``--per-band`` pairs per band shared evenly among the
scans (48 by default: 16 per scan), seeds ``100 + 10 * band + k`` for the ``k``-th scan. Three bands:

- **30-90 %** overlap, rotation up to ``--max-rotation`` degrees (60 by default; uniform axis and angle);
- **10-30 %** overlap, the same rotations;
- **30-90 %, any rotation**: the source then turned about its centroid by a uniform (Haar) random rotation
  (:class:`pcreg.data.RandomTransform` with ``max_rotation=None``, i.e. :func:`pcreg.geometry.random_rotation`
  without a bound; ``ScanPairs(max_rotation=180)`` is uniform in angle, *not* uniform on SO(3)).

Also, as their own rows: held-out :class:`pcreg.data.SyntheticScenes` (``--synthetic`` pairs per band, seeds
200+; training uses other seeds), at 2.5 cm (the classical pipelines and RTE at 1.5 x 2.5 cm).

Methods, in one run on the same pairs:

- **Open3D**: FPFH + Open3D RANSAC + Open3D point-to-plane ICP (``FPFHRansacRegistrator(engine="open3d")``);
- **pcreg classical**: FPFH + pcreg's RANSAC + ICP (``engine="pcreg"``);
- **MT-PCR + ICP**: the ``--weights`` (default: ``MTPCRRegistrator.from_pretrained()``'s recommended ones) as
  shipped, refined by pcreg's point-to-plane ICP (a ``RegistrationPipeline``); its MT-PCR step is the
  **MT-PCR** row (pose and time of that step);
- **MT-PCR + RANSAC + ICP**: the same weights with ``config.inference.pose = "ransac"`` (the authors'
  coarse RANSAC filter, 50000 iterations, 2 and 4 backbone voxels), then ICP; its MT-PCR step is the
  **MT-PCR + RANSAC** row;
- with ``--vote``, also **MT-PCR + ICP, voting** (``VotingRegistrator``: 8 views; eight times the cost).

Every method registers a pair at the pair's own voxel: MT-PCR gets ``voxel_size=pair.extras["voxel_size"]``
(the scan's voxel; it scales the pair to the network's voxel), FPFH and ICP that voxel. A pair is registered
when RRE < 15 degrees and RTE < 12 voxels of its scan (on the synthetic scenes 12 x 3.75 cm = 0.45 m).
Times are those of ``register`` (pair generation excluded; the MT-PCR rows: the step's time inside its
pipeline), one thread unless ``--threads``, after one warm-up call of every method; the method order alternates
from pair to pair. The report names the weights' training data (their ``training_log.json``) and the split.

Run: ``.venv/bin/python benchmarks/bench_accuracy.py`` (writes ``docs/benchmarks/accuracy.md``; ``--quick``:
2 test-scan pairs and 1 synthetic pair per band, a smoke run of every method, no report written unless
``--out``; ``--pairs-json benchmarks/out/accuracy_pairs.json``: every pair's result, for a failure analysis).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table, set_threads, write_report, write_text_atomic  # noqa: E402
from _scans import SPLIT_FILE, data_folder, load_split, scan_names, split_table  # noqa: E402
from bench_classical import _quiet_open3d  # noqa: E402

SPLIT = "test"
HELD_OUT_SCANS = scan_names(SPLIT)
"""The benchmark's test scans (the ``"test"`` split of ``real_scans.json``): no training or validation uses them."""
BANDS = {"30-90 %": (0.3, 0.9), "10-30 %": (0.1, 0.3)}
"""Overlap ranges of the bands with bounded rotations (also used by ``scripts/validate_shipped_model.py``)."""
ANY_ROTATION = "30-90 %, any rotation"
BENCH_BANDS = {"30-90 %": ((0.3, 0.9), False), "10-30 %": ((0.1, 0.3), False), ANY_ROTATION: ((0.3, 0.9), True)}
"""band -> (overlap range, uniform SO(3) rotation); the others turn the source by up to ``max_rotation``."""
SYNTHETIC_VOXEL = 0.025
RRE_MAX, RTE_MAX_VOXELS = 15.0, 12.0
SCAN_SEED, SYNTHETIC_SEED = 100, 200
METHODS = ("open3d", "pcreg", "mtpcr", "mtpcr-icp", "mtpcr-ransac", "mtpcr-ransac-icp")
VOTE = "mtpcr-vote"
AUTO_VOXEL = {"pcreg-auto": "pcreg", "mtpcr-auto": "mtpcr", "mtpcr-icp-auto": "mtpcr-icp"}
"""--auto-voxel: rows with ``voxel_size="auto"`` -> the same method at the scan's tuned voxel."""
LEARNED = ("mtpcr", "mtpcr-icp", "mtpcr-ransac", "mtpcr-ransac-icp", VOTE)
CLASSICAL = ("open3d", "pcreg")
LABEL = {"open3d": "Open3D FPFH+RANSAC+ICP", "pcreg": "pcreg FPFH+RANSAC+ICP", "mtpcr": "MT-PCR",
         "mtpcr-icp": "MT-PCR + ICP", "mtpcr-ransac": "MT-PCR + RANSAC", "mtpcr-ransac-icp": "MT-PCR + RANSAC + ICP",
         VOTE: "MT-PCR + ICP, voting", "pcreg-auto": "pcreg FPFH+RANSAC+ICP, voxel auto",
         "mtpcr-auto": "MT-PCR, voxel auto", "mtpcr-icp-auto": "MT-PCR + ICP, voxel auto"}
#: registrators run per pair -> the rows each gives: (row method, "step" of a pipeline or None for the result)
RUNNERS = {"open3d": (("open3d", None),), "pcreg": (("pcreg", None),),
           "mtpcr-icp": (("mtpcr", "mtpcr"), ("mtpcr-icp", None)),
           "mtpcr-ransac-icp": (("mtpcr-ransac", "mtpcr"), ("mtpcr-ransac-icp", None)),
           VOTE: ((VOTE, None),), "pcreg-auto": (("pcreg-auto", None),),
           "mtpcr-icp-auto": (("mtpcr-auto", "mtpcr"), ("mtpcr-icp-auto", None))}
RANSAC_INFERENCE = {"pose": "ransac"}  # the other InferenceConfig options at their defaults (the authors')


def band_label(band: str, max_rotation: float) -> str:
    """``band`` with its rotations: ``"30-90 %, rotation <= 60 deg"``, ``"30-90 %, any rotation"``."""
    return band if BENCH_BANDS[band][1] else f"{band}, rotation <= {max_rotation:g} deg"


def _haar(pairs, seed: int):
    """``pairs`` with each source turned about its centroid by a uniform random rotation (Haar on SO(3))."""
    from pcreg.data import AugmentedPairs, RandomTransform

    return AugmentedPairs(pairs, RandomTransform(None, center="centroid"), random_state=seed)


def _per_scan(num_pairs: int, num_scans: int, band_index: int) -> list[int]:
    """``num_pairs`` shared evenly among the scans; the remainder goes to the scans from ``band_index`` on
    (so that a small run still covers every scan over the bands)."""
    base, extra = divmod(num_pairs, num_scans)
    return [base + ((k - band_index) % num_scans < extra) for k in range(num_scans)]


def make_pairs(per_group: int, max_rotation: float, *, scans: dict | None = None, synthetic: int | None = None,
               scan_seed: int = SCAN_SEED, synthetic_seed: int = SYNTHETIC_SEED,
               bands: tuple[str, ...] = tuple(BENCH_BANDS)):
    """{(dataset, band): [(pair, voxel, MT-PCR voxel)]}: the benchmark's held-out pairs.

    ``("real scans", band)``: ``per_group`` pairs from ``scans`` (``{name: (points, voxel)}``, default
    ``load_split("test")``) shared evenly, each resampled at its scan's voxel, which is both voxels (and the
    pair's ``extras["voxel_size"]``). ``("synthetic", band)``: ``synthetic`` pairs (default ``per_group``; 0:
    none) at 2.5 cm, the classical voxel 1.5 x 2.5 cm. ``bands``: keys of :data:`BENCH_BANDS`; the
    any-rotation band turns every source by a uniform random rotation, the others by up to ``max_rotation``.
    """
    from pcreg.data import ScanPairs, SyntheticScenes

    unknown = sorted(set(bands) - set(BENCH_BANDS))
    if unknown:
        raise ValueError(f"bands: unknown {unknown}; known: {list(BENCH_BANDS)}")
    scans = load_split(SPLIT) if scans is None else scans
    synthetic = per_group if synthetic is None else synthetic
    groups = {}
    for b, (band, (overlap, so3)) in enumerate(BENCH_BANDS.items()):
        if band not in bands:
            continue
        rotation = 0.0 if so3 else max_rotation  # so3: the uniform rotation comes after (ScanPairs still translates)
        items = []
        counts = _per_scan(per_group, len(scans), b)
        for k, (name, (points, voxel)) in enumerate(scans.items()):
            if not counts[k]:
                continue
            seed = scan_seed + 10 * b + k
            sp = ScanPairs(points, num_pairs=counts[k], overlap_range=overlap, voxel_size=voxel,
                           max_rotation=rotation, random_state=seed, names=[name])
            for p in (_haar(sp, seed) if so3 else sp):
                items.append((p, float(voxel), float(p.extras["voxel_size"])))
        groups[("real scans", band)] = items
        if synthetic:
            syn = SyntheticScenes(synthetic, overlap_range=overlap, max_rotation=rotation,
                                  random_state=synthetic_seed + b)
            groups[("synthetic", band)] = [(p, 1.5 * SYNTHETIC_VOXEL, SYNTHETIC_VOXEL)
                                           for p in (_haar(syn, synthetic_seed + b) if so3 else syn)]
    return groups


# -- the weights -----------------------------------------------------------------------------------------------


def recommended_weights() -> str:
    """The name ``MTPCRRegistrator.from_pretrained()`` loads by default (the recommended weights)."""
    import inspect

    from pcreg.registration import MTPCRRegistrator

    return inspect.signature(MTPCRRegistrator.from_pretrained).parameters["name"].default


def weights_folder(weights: str) -> Path:
    """The folder of ``weights``: a ``PRETRAINED`` name (under ``pcreg/weights``) or a saved Registrator folder.

    Raises:
        FileNotFoundError: neither a pretrained name nor a folder with a ``config.json``.
    """
    import pcreg
    from pcreg.registration.learned import PRETRAINED

    if weights in PRETRAINED:
        return Path(pcreg.__file__).resolve().parent / "weights" / PRETRAINED[weights]
    folder = Path(weights)
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(f"--weights {weights!r} is neither a pretrained name ({sorted(PRETRAINED)}) nor a "
                                "saved MTPCRRegistrator folder (with a config.json)")
    return folder


def load_mtpcr(weights: str, **inference):
    """A fitted MTPCRRegistrator of ``weights`` (a ``PRETRAINED`` name or a saved folder), ``verbose=0``,
    with the ``InferenceConfig`` options ``inference`` changed."""
    from pcreg.registration import MTPCRRegistrator, load
    from pcreg.registration.learned import PRETRAINED

    if weights in PRETRAINED:
        reg = MTPCRRegistrator.from_pretrained(weights, verbose=0)
        if inference:  # a whole config=, so that from_pretrained rebuilds the network with it
            config = reg.config.replace(**{f"inference__{k}": v for k, v in inference.items()})
            reg = MTPCRRegistrator.from_pretrained(weights, verbose=0, config=config)
        return reg
    reg = load(weights_folder(weights))
    if not isinstance(reg, MTPCRRegistrator):
        raise TypeError(f"--weights {weights!r} holds a {type(reg).__name__}, not an MTPCRRegistrator")
    reg.set_params(verbose=0)
    if inference:  # a fitted MTPCRRegistrator applies inference options at register time
        reg.set_params(**{f"config__inference__{k}": v for k, v in inference.items()})
    return reg


def _training_log(folder: Path) -> dict | None:
    path = folder / "training_log.json"
    return json.loads(path.read_text()) if path.is_file() else None


def training_scans(folder: Path) -> list[str]:
    """Every real scan the weights of ``folder`` were trained on, over all phases of its training log."""
    log = _training_log(folder)
    if log is None:
        return []
    return sorted({s for ph in [*log.get("warm_start", []), log] for s in ph.get("data", {}).get("scans", [])})


def training_data_text(folder: Path) -> str:
    """One sentence on the training data of the weights in ``folder``, from its ``training_log.json``
    (every phase), else the "Training data:" paragraph of its ``README.md``."""
    import re

    log = _training_log(folder)
    if log is not None:
        phases = [*log.get("warm_start", []), log]
        steps = sum(int(ph.get("state", {}).get("global_step", 0)) for ph in phases)
        parts = []
        for k, ph in enumerate(phases, 1):
            d = ph.get("data", {})
            rot = ("uniform SO(3) rotations" if d.get("so3") else
                   f"rotations up to {d['max_rotation']:g} deg" if "max_rotation" in d else "rotations not logged")
            pool = f", drawn from {d['pool']}x as many" if d.get("pool", 1) > 1 else ""
            seeds = ""
            if "synthetic_seed" in d or "scan_seed" in d:
                seeds = f", seeds {d.get('synthetic_seed', '?')}/{d.get('scan_seed', '?')}"
            jitter = f", scale jitter {d['scale_jitter']}" if d.get("scale_jitter") else ""
            parts.append(f"stage {k}: {d.get('synthetic', '?')} SyntheticScenes + {d.get('scan', '?')} ScanPairs "
                         f"pairs per epoch{pool}{seeds}, {rot}{jitter}")
        scans = training_scans(folder)
        return (f"{len(phases)} training stage(s), {steps} steps ({'; '.join(parts)}); real scans: "
                f"{', '.join(scans) if scans else 'none'}")
    readme = folder / "README.md"
    if readme.is_file():
        m = re.search(r"Training data:(.*?)(?=\n\n|$)", readme.read_text(), flags=re.S)
        if m:
            return " ".join(m.group(1).split())
    return "not recorded (no training_log.json or README.md in the weights folder)"


# -- the methods -----------------------------------------------------------------------------------------------


def make_methods(weights: str | None = None, *, vote: bool = False, auto_voxel: bool = False):
    """{runner name: registrator} (see :data:`RUNNERS`), the MT-PCR ones with the ``weights``; with
    ``auto_voxel`` also pcreg's classical pipeline and MT-PCR + ICP at ``voxel_size="auto"``."""
    from pcreg.registration import ICPRegistrator, RegistrationPipeline, VotingRegistrator
    from pcreg.registration.classical import FPFHRansacRegistrator

    weights = recommended_weights() if weights is None else weights
    methods = {
        "open3d": FPFHRansacRegistrator(engine="open3d", random_state=0),
        "pcreg": FPFHRansacRegistrator(engine="pcreg", random_state=0),
        "mtpcr-icp": RegistrationPipeline([("mtpcr", load_mtpcr(weights)), ("icp", ICPRegistrator(voxel_size=0.1))]),
        "mtpcr-ransac-icp": RegistrationPipeline([("mtpcr", load_mtpcr(weights, **RANSAC_INFERENCE)),
                                                  ("icp", ICPRegistrator(voxel_size=0.1))]),
    }
    if vote:
        methods[VOTE] = VotingRegistrator(load_mtpcr(weights), ICPRegistrator(voxel_size=0.1))
    if auto_voxel:
        methods["pcreg-auto"] = FPFHRansacRegistrator(voxel_size="auto", engine="pcreg", random_state=0)
        methods["mtpcr-icp-auto"] = RegistrationPipeline([("mtpcr", load_mtpcr(weights).set_params(voxel_size="auto")),
                                                          ("icp", ICPRegistrator(voxel_size="auto"))])
    return methods


def _configure(name: str, reg, voxel: float, data_voxel: float) -> None:
    """Set the registrator ``name`` (a :data:`RUNNERS` key, or ``"mtpcr"``) to a pair's voxels."""
    if name in CLASSICAL:
        reg.set_params(voxel_size=voxel)
    elif name == "mtpcr":
        reg.set_params(voxel_size=data_voxel)
    elif name in ("mtpcr-icp", "mtpcr-ransac-icp"):
        reg.set_params(mtpcr__voxel_size=data_voxel, icp__voxel_size=voxel)
    elif name == VOTE:
        reg.set_params(registrator__voxel_size=data_voxel, refiner__voxel_size=voxel)
    elif name in AUTO_VOXEL:
        pass  # voxel_size="auto": each pair's own estimate
    else:
        raise ValueError(f"unknown method {name!r}")


def _check_inference(methods) -> None:
    """After a call: the RANSAC pipeline's network runs with pose="ransac", the other one as shipped."""
    ransac = methods["mtpcr-ransac-icp"].named_steps["mtpcr"].model_.config.inference
    plain = methods["mtpcr-icp"].named_steps["mtpcr"].model_.config.inference
    if ransac.pose != "ransac" or plain.pose == "ransac":
        raise RuntimeError(f"the MT-PCR networks did not take their inference options: {plain}, {ransac}")


def pose_errors(T, pair, voxel: float) -> tuple[float, float]:
    """(RRE in degrees, RTE in voxels) of the estimate ``T`` (4, 4) against ``pair``'s ground truth."""
    from pcreg.metrics import rotation_error, translation_error

    return (float(rotation_error(T, pair.T_target_source)),
            float(translation_error(T, pair.T_target_source)) / voxel)


def is_registered(rre: float, rte_voxels: float) -> bool:
    """The success rule: RRE < ``RRE_MAX`` degrees and RTE < ``RTE_MAX_VOXELS`` voxels."""
    return bool(rre < RRE_MAX and rte_voxels < RTE_MAX_VOXELS)


def run(groups, methods, *, progress: bool = True):
    """One row per (pair, method of :data:`METHODS`): RRE, RTE (voxels), time, success."""
    first = next(iter(groups.values()))[0]
    for name, reg in methods.items():  # warm-up: numba compilation, Open3D's first call
        _configure(name, reg, first[1], first[2])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reg.register(first[0].source, first[0].target)
    _check_inference(methods)
    rows = []
    names = tuple(methods)
    for (dataset, band), items in groups.items():
        for i, (pair, voxel, data_voxel) in enumerate(items):
            for name in (names if i % 2 == 0 else names[::-1]):
                reg = methods[name]
                _configure(name, reg, voxel, data_voxel)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    res = reg.register(pair.source, pair.target)
                    total = time.perf_counter() - t0
                for method, step in RUNNERS[name]:
                    T = res.transformation if step is None else res.info["steps"][step].transformation
                    dt = total if step is None else res.info["timings"][step]
                    rre, rte = pose_errors(T, pair, voxel)
                    rows.append({"dataset": dataset, "band": band, "method": method, "pair": pair.name,
                                 "scan": pair.name.split(":")[0], "overlap": float(pair.overlap),
                                 "voxel": float(voxel), "rre": rre, "rte": rte, "time": dt,
                                 "ok": is_registered(rre, rte)})
        if progress:
            print(f"{dataset}, {band}: {len(items)} pairs done", flush=True)
    return rows


def summarise(rows, method, dataset=None, band=None, scan=None):
    sel = [r for r in rows if r["method"] == method and (dataset is None or r["dataset"] == dataset)
           and (band is None or r["band"] == band) and (scan is None or r["scan"] == scan)]
    if not sel:
        return None
    return {"n": len(sel), "ok": int(sum(r["ok"] for r in sel)), "recall": float(np.mean([r["ok"] for r in sel])),
            "rre": float(np.median([r["rre"] for r in sel])), "rte": float(np.median([r["rte"] for r in sel])),
            "time": float(np.median([r["time"] for r in sel]))}


def _split_text(scans: dict) -> str:
    table = split_table()["scans"]
    described = ", ".join(f"{n} ({table[n]['sensor']}, {table[n]['unit']}, voxel {scans[n].voxel:g}, "
                          f"{scans[n].points.shape[0]} points)" for n in scans)
    return f"the `{SPLIT}` split of `benchmarks/{SPLIT_FILE.name}`: {described}"


def report(groups, rows, *, command: str, max_rotation: float, weights: str, scans: dict,
           out: Path | None = None, write: bool = True) -> str:
    """The Markdown write-up; written to ``docs/benchmarks/accuracy.md`` (or ``out``) when ``write``."""
    import torch

    from pcreg.registration.learned import PRETRAINED

    methods = [m for m in (*METHODS, VOTE, *AUTO_VOXEL) if any(r["method"] == m for r in rows)]
    learned = [m for m in methods if m in LEARNED]
    bands = [b for b in BENCH_BANDS if any(band == b for (_, band) in groups)]
    folder = weights_folder(weights)
    seen = sorted(set(training_scans(folder)) & set(scans))
    names = list(scans)

    def table(dataset, per_scan):
        out_rows = []
        for band in bands:
            for m in methods:
                s = summarise(rows, m, dataset, band)
                if s is None:
                    continue
                parts = [summarise(rows, m, dataset, band, n) for n in names] if per_scan else []
                out_rows.append([band_label(band, max_rotation), LABEL[m], s["n"], f"{s['recall']:.1%}",
                                 *(f"{p['ok']}/{p['n']}" if p else "-" for p in parts), f"{s['rre']:.2f}",
                                 f"{s['rte']:.2f}", f"{1e3 * s['time']:.0f}"])
        scan_columns = [f"{n}: successes" for n in names] if per_scan else []
        return markdown_table(["overlap, rotation", "method", "pairs", "recall", *scan_columns, "median RRE (deg)",
                               "median RTE (voxels)", "median time / pair (ms)"], out_rows)

    summary = []
    for band in bands:
        cls = {m: summarise(rows, m, "real scans", band) for m in CLASSICAL}
        lrn = {m: summarise(rows, m, "real scans", band) for m in learned}
        if not all(cls.values()) or not all(lrn.values()):
            continue
        best_c = max(CLASSICAL, key=lambda m: cls[m]["ok"])
        best_l = max(learned, key=lambda m: lrn[m]["ok"])
        summary.append([band_label(band, max_rotation), f"{LABEL[best_c]} {cls[best_c]['ok']}/{cls[best_c]['n']}",
                        f"{LABEL[best_l]} {lrn[best_l]['ok']}/{lrn[best_l]['n']}",
                        f"{lrn[best_l]['ok'] - cls[best_c]['ok']:+d}"])
    icp_total = [summarise(rows, "mtpcr-icp", "real scans", b) for b in bands]
    icp_line = (f"MT-PCR + ICP successes over the {len(bands)} bands: "
                f"{sum(s['ok'] for s in icp_total)}/{sum(s['n'] for s in icp_total)}.") if all(icp_total) else ""
    warning = (f"**Warning: these weights were trained on the test scans {', '.join(seen)}; the test rows are not "
               f"held out.**\n\n" if seen else "")
    has_synthetic = any(d == "synthetic" for (d, _) in groups)
    source = (f'`MTPCRRegistrator.from_pretrained("{weights}")`' if weights in PRETRAINED
              else f"the saved folder `{weights}`")
    body = (
        f"Weights `{weights}` ({source}), "
        f"trained on: {training_data_text(folder)}.\n\n"
        f"Test data: {_split_text(scans)}; none in the weights' training data"
        f"{'' if not seen else ' EXCEPT ' + ', '.join(seen)}. Each scan's pairs in its unit at its voxel "
        f"(`ScanPairs` resampled at it; MT-PCR's `voxel_size`, FPFH and ICP at it). "
        f"Success: RRE < {RRE_MAX:g} deg and RTE < {RTE_MAX_VOXELS:g} voxels of the scan; RTE in those voxels. "
        f"The MT-PCR (+ RANSAC) rows are the MT-PCR step of the + ICP pipeline (its pose and time). "
        f"\"any rotation\": uniform on SO(3). torch threads: {torch.get_num_threads()}. Protocol: the script's "
        f"docstring.\n\n{warning}"
        f"### Test scans\n\n{table('real scans', True)}\n\n"
    )
    if summary:
        header = ["overlap, rotation", "best classical", "best MT-PCR", "MT-PCR - classical (pairs)"]
        body += f"### Learned vs classical on the test scans\n\n{markdown_table(header, summary)}\n\n{icp_line}\n\n"
    auto = []
    for band in bands:
        for m, tuned in AUTO_VOXEL.items():
            a, t = summarise(rows, m, "real scans", band), summarise(rows, tuned, "real scans", band)
            if a and t:
                auto.append([band_label(band, max_rotation), LABEL[tuned], f"{t['ok']}/{t['n']}", f"{a['ok']}/{a['n']}",
                             f"{100 * (a['recall'] - t['recall']):+.1f}"])
    if auto:
        header = ["overlap, rotation", "method", "tuned voxel: successes", "voxel auto: successes",
                  "auto - tuned (recall points)"]
        body += (f"### Automatic voxel size on the test scans\n\n{markdown_table(header, auto)}\n\n"
                 f"`voxel_size=\"auto\"` estimates each pair's voxel from its points "
                 f"(`pcreg.ops.estimate_voxel_size`); success is still judged in the scan's tuned voxels.\n\n")
    if has_synthetic:
        body += f"### Synthetic scenes (held-out seeds)\n\n{table('synthetic', False)}\n"
    if write:
        title = "Accuracy on the held-out test scans: MT-PCR vs classical pipelines"
        if out is None:
            write_report("accuracy", title, command, body)
        else:
            from _common import git_revision, machine_description

            write_text_atomic(out, f"<!-- {title} -->\n\n- Machine: {machine_description()}\n- Revision "
                                   f"{git_revision()}\n- Command: `{command}`\n\n{body.rstrip()}\n")
    return body


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None,
                    help="MT-PCR weights: a pretrained name or a saved MTPCRRegistrator folder (default: the "
                         "recommended MTPCRRegistrator.from_pretrained weights)")
    ap.add_argument("--per-band", "--per-group", dest="per_band", type=int, default=48,
                    help="test-scan pairs per band, shared evenly among the test scans (default 48)")
    ap.add_argument("--synthetic", type=int, default=24, help="synthetic pairs per band (default 24; 0: none)")
    ap.add_argument("--max-rotation", type=float, default=60.0,
                    help="largest rotation of the two bounded bands, degrees (default 60)")
    ap.add_argument("--vote", action="store_true", help="also MT-PCR + ICP in a VotingRegistrator (8x the cost)")
    ap.add_argument("--auto-voxel", action="store_true",
                    help="also pcreg's classical pipeline and MT-PCR + ICP with voxel_size='auto'")
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    ap.add_argument("--quick", action="store_true",
                    help="2 test-scan pairs and 1 synthetic pair per band, every method; no report unless --out")
    ap.add_argument("--out", type=Path, default=None, help="write the report there instead of docs/benchmarks")
    ap.add_argument("--pairs-json", type=Path, default=None,
                    help="also write every (pair, method) result there: RRE, RTE (voxels), time, success")
    args = ap.parse_args(argv)
    if args.per_band < 1 or args.synthetic < 0 or args.threads < 1:
        ap.error("--per-band and --threads must be >= 1, --synthetic >= 0")
    if not 0 <= args.max_rotation <= 180:
        ap.error(f"--max-rotation must be in [0, 180], got {args.max_rotation:g}")
    weights = args.weights or recommended_weights()
    try:
        weights_folder(weights)
        data_folder()
    except FileNotFoundError as exc:
        ap.error(str(exc))
    set_threads(args.threads)
    _quiet_open3d()
    per_band, synthetic = (2, 1) if args.quick else (args.per_band, args.synthetic)
    scans = load_split(SPLIT)
    groups = make_pairs(per_band, args.max_rotation, scans=scans, synthetic=synthetic)
    methods = make_methods(weights, vote=args.vote, auto_voxel=args.auto_voxel)
    t0 = time.perf_counter()
    rows = run(groups, methods)
    print(f"{len(rows)} results in {(time.perf_counter() - t0) / 60:.1f} minutes", flush=True)
    given = argv if argv is not None else sys.argv[1:]
    command = "python benchmarks/bench_accuracy.py" + (" " + " ".join(given) if given else "")
    body = report(groups, rows, command=command, max_rotation=args.max_rotation, weights=weights, scans=scans,
                  out=args.out, write=not args.quick or args.out is not None)
    if args.quick or args.out is not None:
        print(body)
    if args.pairs_json is not None:
        write_text_atomic(args.pairs_json, json.dumps({"command": command, "weights": weights, "rows": rows},
                                                      indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
