"""The authors' checkpoints: MT-PCR (an1iu/MT-PCR) and CAST (RenlangHuang/CAST) weights in pcreg's network.

**What is read.** A checkpoint of the authors' trainer (``engine/trainer.py``, ``save_snapshot``) is a
``torch.save`` of ``{"epoch", "iteration", "model", "optimizer", "scheduler"}``; CAST publishes its weights
in that form as ``.pth.tar`` files. :func:`read_upstream_checkpoint` opens it with
``torch.load(weights_only=True)`` (pcreg never unpickles an object) and returns the ``model`` entry, the
state dict; everything else in the file is ignored.

**Which preset.** A checkpoint loads only into a network that computes the authors' function, one of
:data:`UPSTREAM_PRESETS`: ``"3dmatch"`` / ``"kitti"`` (MT-PCR, coarse module ``mamba.*``) and
``"cast-3dmatch"`` / ``"cast-kitti"`` (CAST, coarse module ``transformer.*``). The sizes may differ from the
preset (a model trained with other widths loads into ``MTPCRConfig.preset("3dmatch", coarse__d_model=...)``);
the options may not, except the ``inference`` section, the scan ``backend`` and the options that only change
the initial weights (``backbone.kpconv_init``, ``backbone.kernel_disposition``, ``coarse.mamba_init``).
Before any tensor is mapped, :func:`convert_upstream_state_dict` refuses, with a message that says what to
use instead: a file of another network (GeoTransformer's, pcreg's own), an MT-PCR file for a CAST preset or
the other way round, a KITTI file (5 backbone stages) for a 3DMatch preset or the other way round, and a
configuration that is not upstream-exact (``"pcreg-3dmatch"``, ``"cpu-small"``: pcreg's own variants,
without the authors' biases, norms, ...).

**Mapping rules** (authors' key -> key of :class:`~pcreg.models.MTPCR`; ``{i}``, ``{j}``: block indices):

| authors' | pcreg |
|---|---|
| ``backbone.encoder1_1.{KPConv,norm.norm}`` | ``backbone.stem_conv.{conv,norm}`` |
| ``backbone.encoder1_2``, ``backbone.encoder.{i}.{j}`` (residual blocks) | ``backbone.stem_res``, ``backbone.encoders.{i}.{j}`` |
| in a residual block: ``KPConv``, ``norm.norm``, ``unary_shortcut`` | ``conv.conv``, ``conv.norm``, ``shortcut`` |
| ``backbone.decoder.{k}`` (coarse to fine) | ``backbone.decoders.{L-3-k}`` (fine to coarse) |
| any UnaryBlock: ``mlp``, ``norm.norm`` | ``linear``, ``norm`` |
| ``KPConv.kernel_points`` (a frozen parameter) | ``conv.kernel_points`` (a buffer) |
| ``backbone.detector.{convs.0,convs.1,mlp.0,mlp.1}`` | ``detector.{embed1,embed2,sigma_unary,sigma_linear}`` |
| ``backbone.desc_extractor.mlp.{0,1}`` | ``detector.{desc1,desc2}`` |
| ``mamba.`` / ``transformer.`` + ``in_proj1``, ``in_proj2`` | ``coarse.superpoint_proj``, ``coarse.node_proj`` |
| ``...linear_cross_attention`` | ``coarse.node_cross`` |
| ``...self_attentions.{i}``, ``...cross_attentions.{i}`` | ``coarse.superpoint_stack.blocks.{i}.{self_stage,cross_stage}`` |
| MT-PCR self stage: ``mamba.mamba``, ``linear``, ``norm``, ``output.{expand,squeeze,norm}`` | ``blocks.0.mixer``, ``blocks.0.proj``, ``blocks.0.norm``, ``ffns.0.{fc1,fc2,norm}`` |
| Transformer layers: ``attention.attention.proj_{q,k,v,p}``, ``attention.linear``, ``attention.norm``, ``output`` | ``attention.proj_{q,k,v,p}``, ``attention.proj_out``, ``norm``, ``ffn`` |
| ``transformer.embed.proj_{d,a}`` (CAST) | ``coarse.superpoint_stack.embedding.proj_{d,a}`` |
| ``...{up,down}sampling.{i}.unary.{j}``, ``...{up,down}sampling.{i}.output`` | ``coarse.{up,down}_inner.{i}.{j}``, ``coarse.{up,down}_outer.{i}`` |
| ``...consistency_aware_attentions.{i}``, ``...spot_guided_attentions.{i}`` | ``coarse.seed_attention.{i}``, ``coarse.spot_attention.{i}`` |
| sparse layers: ``proj_{q,k,v}``, ``linear``, ``norm``, ``output`` | ``attention.proj_{q,k,v}``, ``attention.proj_out``, ``norm``, ``ffn`` |
| ``out_proj``, ``overlap_head.{0,1,2}`` | ``coarse_proj``, ``overlap_head.{0,1,2}`` |
| ``keypoint_matching.{W,proj_q,proj_k}``, ``corres_embedding`` | ``keypoint_matching.{W,proj_q,proj_k}``, ``keypoint_matching.feature`` |
| ``consistency_filter.{sigma_spat,layer,mlps.{i},classifier}`` | ``inlier_filter.{sigma_spat,input,unaries.{i},classifier}`` |
| ``consistency_filter.attns.{i}.{attention.proj_{q,k,v},linear,norm}`` | ``inlier_filter.{attentions.{i}.proj_{q,k,v},attentions.{i}.proj_out,norms.{i}}`` |
| ``descriptor``, ``fine_matching.W`` | ``fine_matching.proj``, ``fine_matching.W`` |

**What is unused, and why** (:data:`UNUSED_BY_DESIGN`): MT-PCR builds an ``order_indicator`` MLP whose calls
are commented out, and computes a geometric structure embedding (``mamba.embed``) that its Mamba layer
ignores; both networks store the sinusoid frequencies ``embed.embedding.div_term`` (a constant that pcreg
computes; CAST's is checked against it); both build their consistency-aware layers with a rotary positional
encoding (``rpe.linear``) that the forward never feeds coordinates to. Every other tensor of the file must
map to a pcreg tensor and every pcreg tensor must receive one: anything else is an error naming the keys,
and the model is loaded with ``strict=True``. Values keep the checkpoint's numbers, cast to the dtype of the
pcreg tensor.

Examples:
    >>> from pcreg.models.upstream import UNUSED_BY_DESIGN, UPSTREAM_PRESETS
    >>> UPSTREAM_PRESETS["cast-kitti"].network, UPSTREAM_PRESETS["cast-kitti"].coarse_prefix
    ('cast', 'transformer.')
    >>> "mamba.order_indicator.*" in UNUSED_BY_DESIGN
    True
"""

from __future__ import annotations

import math
import os
import pickle
import pickletools
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ..exceptions import UnsafePickleError
from .config import PRESETS, MTPCRConfig
from .mtpcr import MTPCR

__all__ = [
    "UPSTREAM_PRESETS",
    "UNUSED_BY_DESIGN",
    "UpstreamPreset",
    "convert_upstream_state_dict",
    "load_upstream",
    "read_upstream_checkpoint",
]


class UpstreamPreset(NamedTuple):
    """What an upstream-exact preset of :data:`PRESETS` reproduces.

    Attributes:
        network: ``"mtpcr"`` or ``"cast"``.
        dataset: ``"3dmatch"`` or ``"kitti"`` (the authors' ``config/<dataset>.json``).
        coarse_prefix: top-level prefix of the coarse module in the authors' state dict
            (``"mamba."`` / ``"transformer."``).
        num_stages: backbone stages (4 on 3DMatch, 5 on KITTI).
        repository: the authors' GitHub repository.
    """

    network: str
    dataset: str
    coarse_prefix: str
    num_stages: int
    repository: str


UPSTREAM_PRESETS: Mapping[str, UpstreamPreset] = MappingProxyType({
    "3dmatch": UpstreamPreset("mtpcr", "3dmatch", "mamba.", 4, "an1iu/MT-PCR"),
    "kitti": UpstreamPreset("mtpcr", "kitti", "mamba.", 5, "an1iu/MT-PCR"),
    "cast-3dmatch": UpstreamPreset("cast", "3dmatch", "transformer.", 4, "RenlangHuang/CAST"),
    "cast-kitti": UpstreamPreset("cast", "kitti", "transformer.", 5, "RenlangHuang/CAST"),
})
"""The presets of :data:`PRESETS` that compute the authors' function, by name: which network and dataset."""

UNUSED_BY_DESIGN: Mapping[str, str] = MappingProxyType({
    "mamba.order_indicator.*": (
        "MT-PCR builds order_indicator (Linear-GELU-Linear) in SpotGuidedGeoMamba.__init__ but every call to it "
        "is commented out in its forward: it never touches a feature"),
    "mamba.embed.*": (
        "MT-PCR computes the geometric structure embedding and hands it to RPEMambaLayer, whose RPEMamba.forward "
        "ignores position_states: it has no effect on any output"),
    "*.embed.embedding.div_term": (
        "a constant buffer, the sinusoid frequencies exp(-2i ln(1e4) / d); pcreg computes them (CAST's value is "
        "checked against them)"),
    "*.consistency_aware_attentions.{i}.rpe.linear.*": (
        "the consistency-aware layers are built with pe=True (a rotary positional encoding) but the forward "
        "never passes input_coord / memory_coord, so rpe is never applied"),
})
"""The authors' tensors that pcreg does not need, as key patterns (``*``: anything, ``{i}``: a block index),
each with its reason. Nothing else of a checkpoint is dropped."""

_NETWORK_NAMES = {"mtpcr": "MT-PCR", "cast": "CAST"}
_ARTICLE = {"mtpcr": "an", "cast": "a"}
_DATASET_NAMES = {"3dmatch": "3DMatch", "kitti": "KITTI"}
_BLOCK_NETWORK = {"hybrid": "mtpcr", "geometric": "cast"}
_SHOW = 5  # keys shown in a message

#: options that only change the initial weights (a checkpoint replaces them all) or how a kernel runs
_FREE_OPTIONS = frozenset({"coarse__backend", "coarse__mamba_init", "backbone__kpconv_init",
                           "backbone__kernel_disposition"})
#: numbers that select the authors' form rather than a size of their configuration file
_FIXED_NUMBERS = frozenset({"coarse__linear_eps", "coarse__grid_size", "fine__svd_eps"})


def _pattern(p: str) -> re.Pattern[str]:
    return re.compile(re.escape(p).replace(r"\{i\}", r"\d+").replace(r"\*", ".*"))


_UNUSED_RE = tuple((p, _pattern(p)) for p in UNUSED_BY_DESIGN)

# ---------------------------------------------------------------------------------------------------------
# reading the file


def _label(path: Any) -> str:
    return repr(os.fspath(path))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def _pickles_complete(path: Path, count: int = 5) -> bool:
    """Whether the first ``count`` pickles of a legacy-format file parse to their STOP (nothing is executed)."""
    with open(path, "rb") as f:
        try:
            for _ in range(count):
                for _op in pickletools.genops(f):
                    pass
        except (ValueError, EOFError, pickle.UnpicklingError):
            return False
    return True


def _legacy_magic(path: Path) -> bool:
    """Whether the file starts with the magic number of torch's legacy (non-zip) format."""
    with open(path, "rb") as f:
        try:
            for op, arg, _pos in pickletools.genops(f):
                if op.name in ("LONG1", "LONG4", "INT", "LONG", "BININT"):
                    return arg == 0x1950A86A20F9469CFC6C
        except (ValueError, EOFError, pickle.UnpicklingError):
            return False
    return False


def read_upstream_checkpoint(path: str | os.PathLike) -> dict[str, Tensor]:
    """The state dict (the ``model`` entry) of an authors' checkpoint file, read without unpickling objects.

    The file is read with ``torch.load(path, map_location="cpu", weights_only=True)``; ``optimizer``,
    ``scheduler``, ``epoch``, ``iteration`` and any other entry are ignored. The checks run before anything
    else, each naming the file and the fix.

    Args:
        path: a ``.pth`` / ``.pth.tar`` file written by the authors' trainer (``torch.save`` of a dict with a
            ``model`` entry).

    Returns:
        ``{key: tensor}`` on the CPU, in the file's order and dtypes.

    Shape:
        - Output: the authors' shapes (e.g. ``backbone.encoder1_1.KPConv.weights``: (15, 1, 64))

    Raises:
        FileNotFoundError: no such file.
        UnsafePickleError: (a ValueError) the file needs objects to be unpickled (a class of the authors' code,
            numpy arrays, ...): pcreg never unpickles; the message says how to re-save it as plain tensors.
        ValueError: an empty, truncated or corrupted file, a file that is not a ``torch.save`` file, or one
            that holds no dict, no ``model`` entry, or a ``model`` with values that are not tensors.

    Examples:
        >>> read_upstream_checkpoint("no-such-file.pth.tar")
        Traceback (most recent call last):
          ...
        FileNotFoundError: no upstream checkpoint at 'no-such-file.pth.tar'
    """
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike naming a checkpoint file, got {type(path).__name__}")
    name = _label(path)
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no upstream checkpoint at {name}")
    if p.is_dir():
        raise ValueError(f"{name} is a directory, not a checkpoint file: pass the .pth / .pth.tar file itself")
    size = p.stat().st_size
    if size == 0:
        raise ValueError(f"{name} is empty (0 bytes): an interrupted download or copy? Fetch the file again")
    with open(p, "rb") as f:
        head = f.read(4)
    redo = "fetch or copy the file again (the authors' files are torch.save dicts)"
    if head == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(p) as z:
                members = z.namelist()
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ValueError(f"{name} is truncated or corrupted ({size} bytes; a zip archive without a readable "
                             f"index: {_first_line(exc)}): {redo}") from exc
        if not any(m == "data.pkl" or m.endswith("/data.pkl") for m in members):
            raise ValueError(f"{name} is a zip archive but not a torch.save file (no data.pkl among its "
                             f"{len(members)} members): pass the checkpoint itself, not an archive of it")
        legacy = False
    elif head[:1] == b"\x80":  # a pickle stream: torch's legacy format (it starts with its magic number)?
        if not _legacy_magic(p):
            raise ValueError(f"{name} is a plain pickle, not a torch.save file: pcreg reads checkpoints with "
                             f"torch.load(weights_only=True) only; re-save the tensors with torch.save")
        legacy = True
    else:
        raise ValueError(f"{name} is not a torch.save file (it starts with the bytes {head!r}, neither a zip "
                         f"archive nor a pickle stream): {redo}")

    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if legacy and not _pickles_complete(p):
            raise ValueError(f"{name} is truncated or corrupted ({size} bytes; its pickle stream ends before "
                             f"its STOP): {redo}") from exc
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f" (it needs {found.group(1)})" if found else ""
        raise UnsafePickleError(
            f"{name} holds objects that only unpickling could rebuild{what}; torch.load(weights_only=True) "
            f"refused it, and pcreg never unpickles a file. If you trust the file, re-save its weights as plain "
            f"tensors in your own session: ckpt = torch.load(path, weights_only=False); "
            f"torch.save({{'model': {{k: v.detach().cpu() for k, v in ckpt['model'].items()}}}}, 'plain.pth.tar')"
        ) from exc
    except Exception as exc:  # RuntimeError, EOFError, KeyError, ... from a damaged file
        raise ValueError(f"{name} could not be read by torch.load ({_first_line(exc)}): it "
                         f"is truncated, corrupted or not a torch.save file; {redo}") from exc

    if not isinstance(obj, dict):
        raise ValueError(f"{name} holds a {type(obj).__name__}, not the dict of an authors' checkpoint "
                         f"({{'epoch', 'iteration', 'model', 'optimizer', 'scheduler'}}): pass the file that "
                         f"engine/trainer.py save_snapshot wrote")
    if "model" not in obj:
        keys = [k for k in obj][:_SHOW]
        if obj and all(isinstance(v, Tensor) for v in obj.values()):
            hint = ("it looks like a bare state dict (what engine/trainer.py save_model writes): re-save it as "
                    "torch.save({'model': state_dict}, path)")
        else:
            hint = "pass the file that engine/trainer.py save_snapshot wrote (its 'model' entry is the state dict)"
        raise ValueError(f"{name} has no 'model' entry (its {len(obj)} entries start with {keys}): {hint}")
    model = obj["model"]
    if not isinstance(model, dict):
        raise ValueError(f"{name}: the 'model' entry is a {type(model).__name__}, not a state dict "
                         f"(a dict of tensors): pass the file that engine/trainer.py save_snapshot wrote")
    if not model:
        raise ValueError(f"{name}: the 'model' entry is empty: the checkpoint holds no weights")
    bad_keys = [k for k in model if not isinstance(k, str)]
    if bad_keys:
        raise ValueError(f"{name}: the 'model' entry has {len(bad_keys)} key(s) that are not strings "
                         f"({bad_keys[:_SHOW]}): a state dict maps tensor names to tensors")
    bad = [(k, type(v).__name__) for k, v in model.items() if not isinstance(v, Tensor)]
    if bad:
        shown = ", ".join(f"{k!r} ({t})" for k, t in bad[:_SHOW])
        raise ValueError(f"{name}: {len(bad)} value(s) of the 'model' entry are not tensors: {shown}"
                         f"{', ...' if len(bad) > _SHOW else ''}; a state dict maps tensor names to tensors")
    return dict(model)


# ---------------------------------------------------------------------------------------------------------
# what the file is, and whether the configuration fits it


class _FileInfo(NamedTuple):
    network: str
    root: str  # "mamba" or "transformer"
    num_stages: int | None
    preset: str | None  # the upstream preset of this network and stage count, if any


def _shown(keys: list[str]) -> str:
    keys = sorted(keys)
    more = f" and {len(keys) - _SHOW} more" if len(keys) > _SHOW else ""
    return ", ".join(map(repr, keys[:_SHOW])) + more


def _identify(state: Mapping[str, Tensor]) -> _FileInfo:
    tops = {k.split(".", 1)[0] for k in state}
    if {"coarse", "inlier_filter"} & tops and not {"mamba", "transformer", "consistency_filter"} & tops:
        raise ValueError("this is a state dict of pcreg's own MTPCR (keys 'coarse.*', 'inlier_filter.*'), not an "
                         "authors' checkpoint: load it with MTPCR(config).load_state_dict(state), or a saved "
                         "Registrator folder with pcreg.registration.load")
    if not {"consistency_filter", "keypoint_matching", "corres_embedding"} & tops:
        if "backbone" in tops and ("transformer" in tops or "optimal_transport" in tops):
            extra = ", 'optimal_transport.alpha'" if "optimal_transport.alpha" in state else ""
            raise ValueError(
                f"this looks like a GeoTransformer checkpoint (qinzheng93/GeoTransformer: 'backbone.*', "
                f"'transformer.*'{extra} and no 'consistency_filter.*' / 'keypoint_matching.*'): pcreg loads the "
                f"checkpoints of MT-PCR (an1iu/MT-PCR) and CAST (RenlangHuang/CAST) only")
        raise ValueError(f"this is not an MT-PCR or CAST checkpoint: none of its {len(state)} keys is under "
                         f"'consistency_filter.' or 'keypoint_matching.' (its top-level names: "
                         f"{sorted(tops)[:8]}); pcreg loads the checkpoints of an1iu/MT-PCR and RenlangHuang/CAST")
    if ("mamba" in tops) == ("transformer" in tops):
        which = "both 'mamba.*' and 'transformer.*'" if "mamba" in tops else "neither 'mamba.*' nor 'transformer.*'"
        raise ValueError(f"the checkpoint has {which}: an MT-PCR file has its coarse module under 'mamba.', a CAST "
                         f"file under 'transformer.'; this file is neither (a modified network?)")
    network, root = ("mtpcr", "mamba") if "mamba" in tops else ("cast", "transformer")
    encoders = {int(m.group(1)) for k in state if (m := re.match(r"backbone\.encoder\.(\d+)\.", k))}
    num_stages = max(encoders) + 2 if encoders else None
    preset = next((n for n, u in UPSTREAM_PRESETS.items() if u.network == network and u.num_stages == num_stages),
                  None)
    return _FileInfo(network, root, num_stages, preset)


def _as_config(config: Any, name: str = "config") -> MTPCRConfig:
    if isinstance(config, str):
        if config not in PRESETS:
            raise ValueError(f"{name}: unknown preset {config!r}; the authors' checkpoints load into "
                             f"{sorted(UPSTREAM_PRESETS)}")
        return PRESETS[config]
    if not isinstance(config, MTPCRConfig):
        raise TypeError(f"{name} must be an MTPCRConfig or a preset name ({sorted(UPSTREAM_PRESETS)}), got "
                        f"{type(config).__name__}")
    return config


def _differences(config: MTPCRConfig, reference: MTPCRConfig) -> list[tuple[str, Any, Any]]:
    """The options of ``config`` that differ from the authors' ``reference`` (sizes excluded)."""
    mine, theirs = config.get_params(), reference.get_params()
    out = []
    for key, u in theirs.items():
        if key.count("__") != 1 or key.startswith("inference__") or key in _FREE_OPTIONS:
            continue
        if key in ("coarse__block", "coarse__use_overlap_head"):
            continue  # checked on their own, with their own message
        c = mine[key]
        if key == "coarse__orders":
            if set(c) != set(u):
                out.append((key, c, u))
        elif (isinstance(u, (bool, str)) or u is None or c is None or key in _FIXED_NUMBERS) and c != u:
            out.append((key, c, u))
    return out


def _check_fit(info: _FileInfo, config: MTPCRConfig, state: Mapping[str, Tensor]) -> None:
    """Refuse a configuration that does not fit the file, before any tensor is mapped."""
    file_kind = _NETWORK_NAMES[info.network]
    if info.preset is not None:
        file_kind += " " + _DATASET_NAMES[UPSTREAM_PRESETS[info.preset].dataset]
        use = f"use the preset {info.preset!r}"
    else:
        use = (f"use a configuration with backbone.num_stages={info.num_stages} built from the "
               f"{'3dmatch' if info.network == 'mtpcr' else 'cast-3dmatch'} preset")
    block = config.coarse.block
    config_network = _BLOCK_NETWORK.get(block)
    if config_network is not None and config_network != info.network:
        raise ValueError(f"{_ARTICLE[info.network]} {file_kind} checkpoint (its coarse module is under "
                         f"'{info.root}.') given {_ARTICLE[config_network]} {_NETWORK_NAMES[config_network]} "
                         f"configuration (coarse.block={block!r}): {use}")
    stages = config.backbone.num_stages
    if info.num_stages is not None and stages != info.num_stages:
        dataset = {u.num_stages: _DATASET_NAMES[u.dataset] for u in UPSTREAM_PRESETS.values()}
        theirs = dataset.get(stages, "another")
        raise ValueError(f"{_ARTICLE[info.network]} {file_kind} checkpoint ({info.num_stages} backbone stages: "
                         f"its last encoder is "
                         f"'backbone.encoder.{info.num_stages - 2}.*') given a configuration with "
                         f"backbone.num_stages={stages} (a {theirs} preset?): {use}")
    ref_name = info.preset or ("3dmatch" if info.network == "mtpcr" else "cast-3dmatch")
    diffs = _differences(config, PRESETS[ref_name])
    if config_network is None:
        diffs.insert(0, ("coarse__block", block, "hybrid" if info.network == "mtpcr" else "geometric"))
    if diffs:
        shown = ", ".join(f"{k.replace('__', '.')}={c!r} (authors': {u!r})" for k, c, u in diffs[:_SHOW])
        more = f" and {len(diffs) - _SHOW} more" if len(diffs) > _SHOW else ""
        raise ValueError(
            f"the configuration is not upstream-exact: {len(diffs)} option(s) differ from the authors' code "
            f"(PRESETS[{ref_name!r}]): {shown}{more}. Its modules would not compute the authors' function (and "
            f"lack tensors of the file, such as the biases); {use} (sizes and the inference section may be "
            f"changed: MTPCRConfig.preset({ref_name!r}, ...))")
    has_head = any(k.startswith("overlap_head.") for k in state)
    if has_head != config.coarse.use_overlap_head:
        what = "an overlap head ('overlap_head.*')" if has_head else "no overlap head"
        raise ValueError(f"the {file_kind} checkpoint has {what} but coarse.use_overlap_head is "
                         f"{config.coarse.use_overlap_head}: {use}")


# ---------------------------------------------------------------------------------------------------------
# the key rules (authors' name -> pcreg name); None: no pcreg counterpart


def _sub(rules: tuple[tuple[str, str], ...], rest: str) -> str | None:
    for pattern, replacement in rules:
        m = re.fullmatch(pattern, rest)
        if m:
            return m.expand(replacement)
    return None


_WB = r"(weight|bias)"
_UNARY = ((rf"mlp\.{_WB}", r"linear.\1"), (rf"norm\.norm\.{_WB}", r"norm.\1"))
_KPCONV = ((r"KPConv\.(weights|bias|kernel_points)", r"conv.\1"), (rf"norm\.norm\.{_WB}", r"norm.\1"))
_RESIDUAL = (
    (r"KPConv\.(weights|bias|kernel_points)", r"conv.conv.\1"),
    (rf"norm\.norm\.{_WB}", r"conv.norm.\1"),
    (rf"(unary1|unary2)\.mlp\.{_WB}", r"\1.linear.\2"),
    (rf"(unary1|unary2)\.norm\.norm\.{_WB}", r"\1.norm.\2"),
    (rf"unary_shortcut\.mlp\.{_WB}", r"shortcut.linear.\1"),
    (rf"unary_shortcut\.norm\.norm\.{_WB}", r"shortcut.norm.\1"),
)
_TRANSFORMER = (  # TransformerLayer, LinearTransformerLayer, RPETransformerLayer
    (rf"attention\.attention\.proj_([qkvp])\.{_WB}", r"attention.proj_\1.\2"),
    (rf"attention\.linear\.{_WB}", r"attention.proj_out.\1"),
    (rf"attention\.norm\.{_WB}", r"norm.\1"),
    (rf"output\.(expand|squeeze|norm)\.{_WB}", r"ffn.\1.\2"),
)
_SPARSE = (  # SparseTransformerLayer (consistency-aware and spot-guided)
    (rf"proj_([qkv])\.{_WB}", r"attention.proj_\1.\2"),
    (rf"linear\.{_WB}", r"attention.proj_out.\1"),
    (rf"norm\.{_WB}", r"norm.\1"),
    (rf"output\.(expand|squeeze|norm)\.{_WB}", r"ffn.\1.\2"),
)
_MAMBA = (  # RPEMambaLayer (post-norm) -> a one-layer MambaEncoder
    (r"mamba\.mamba\.(A_log|D|in_proj\.weight|conv1d\.weight|conv1d\.bias|x_proj\.weight|dt_proj\.weight"
     r"|dt_proj\.bias|out_proj\.weight)", r"blocks.0.mixer.\1"),
    (rf"linear\.{_WB}", r"blocks.0.proj.\1"),
    (rf"norm\.{_WB}", r"blocks.0.norm.\1"),
    (rf"output\.expand\.{_WB}", r"ffns.0.fc1.\1"),
    (rf"output\.squeeze\.{_WB}", r"ffns.0.fc2.\1"),
    (rf"output\.norm\.{_WB}", r"ffns.0.norm.\1"),
)
_FILTER = (
    (r"sigma_spat", r"sigma_spat"),
    (rf"layer\.{_WB}", r"input.\1"),
    (rf"mlps\.(\d+)\.mlp\.{_WB}", r"unaries.\1.linear.\2"),
    (rf"mlps\.(\d+)\.norm\.norm\.{_WB}", r"unaries.\1.norm.\2"),
    (rf"attns\.(\d+)\.attention\.proj_([qkv])\.{_WB}", r"attentions.\1.proj_\2.\3"),
    (rf"attns\.(\d+)\.linear\.{_WB}", r"attentions.\1.proj_out.\2"),
    (rf"attns\.(\d+)\.norm\.{_WB}", r"norms.\1.\2"),
    (rf"classifier\.(\d+)\.{_WB}", r"classifier.\1.\2"),
)
_DETECTOR = (
    (r"convs\.0\.(.+)", "embed1", _UNARY),
    (r"convs\.1\.(.+)", "embed2", _UNARY),
    (r"mlp\.0\.(.+)", "sigma_unary", _UNARY),
    (r"mlp\.1\.(.+)", "sigma_linear", ((_WB, r"\1"),)),
)


def _prefixed(prefix: str, rules: tuple[tuple[str, str], ...], rest: str) -> str | None:
    out = _sub(rules, rest)
    return None if out is None else prefix + out


def _map_key(key: str, info: _FileInfo, num_stages: int) -> str | None:
    """The pcreg key of the authors' ``key`` (None: no rule gives it one)."""
    head, _, rest = key.partition(".")
    if head == "backbone":
        if m := re.fullmatch(r"encoder1_1\.(.+)", rest):
            return _prefixed("backbone.stem_conv.", _KPCONV, m.group(1))
        if m := re.fullmatch(r"encoder1_2\.(.+)", rest):
            return _prefixed("backbone.stem_res.", _RESIDUAL, m.group(1))
        if m := re.fullmatch(r"encoder\.(\d+)\.(\d+)\.(.+)", rest):
            return _prefixed(f"backbone.encoders.{m.group(1)}.{m.group(2)}.", _RESIDUAL, m.group(3))
        if m := re.fullmatch(r"decoder\.(\d+)\.unary\.(.+)", rest):
            j = num_stages - 3 - int(m.group(1))  # theirs run coarse to fine, pcreg's fine to coarse
            return None if j < 0 else _prefixed(f"backbone.decoders.{j}.", _UNARY, m.group(2))
        if m := re.fullmatch(r"detector\.(.+)", rest):
            for pattern, name, rules in _DETECTOR:
                if d := re.fullmatch(pattern, m.group(1)):
                    return _prefixed(f"detector.{name}.", rules, d.group(1))
            return None
        if m := re.fullmatch(r"desc_extractor\.mlp\.([01])\.(.+)", rest):
            return _prefixed(f"detector.desc{int(m.group(1)) + 1}.", _UNARY, m.group(2))
        return None
    if head == info.root:
        if m := re.fullmatch(rf"in_proj([12])\.{_WB}", rest):
            return f"coarse.{'superpoint' if m.group(1) == '1' else 'node'}_proj.{m.group(2)}"
        if m := re.fullmatch(r"linear_cross_attention\.(.+)", rest):
            return _prefixed("coarse.node_cross.", _TRANSFORMER, m.group(1))
        if m := re.fullmatch(rf"embed\.(proj_[da])\.{_WB}", rest):
            return f"coarse.superpoint_stack.embedding.{m.group(1)}.{m.group(2)}"
        if m := re.fullmatch(r"self_attentions\.(\d+)\.(.+)", rest):
            rules = _MAMBA if info.network == "mtpcr" else _TRANSFORMER
            return _prefixed(f"coarse.superpoint_stack.blocks.{m.group(1)}.self_stage.", rules, m.group(2))
        if m := re.fullmatch(r"cross_attentions\.(\d+)\.(.+)", rest):
            return _prefixed(f"coarse.superpoint_stack.blocks.{m.group(1)}.cross_stage.", _TRANSFORMER, m.group(2))
        if m := re.fullmatch(r"(up|down)sampling\.(\d+)\.unary\.(\d+)\.(.+)", rest):
            return _prefixed(f"coarse.{m.group(1)}_inner.{m.group(2)}.{m.group(3)}.", _UNARY, m.group(4))
        if m := re.fullmatch(r"(up|down)sampling\.(\d+)\.output\.(.+)", rest):
            return _prefixed(f"coarse.{m.group(1)}_outer.{m.group(2)}.", _UNARY, m.group(3))
        if m := re.fullmatch(r"consistency_aware_attentions\.(\d+)\.(.+)", rest):
            return _prefixed(f"coarse.seed_attention.{m.group(1)}.", _SPARSE, m.group(2))
        if m := re.fullmatch(r"spot_guided_attentions\.(\d+)\.(.+)", rest):
            return _prefixed(f"coarse.spot_attention.{m.group(1)}.", _SPARSE, m.group(2))
        return None
    if head == "out_proj":
        return _prefixed("coarse_proj.", ((_WB, r"\1"),), rest)
    if head == "overlap_head":
        if m := re.fullmatch(r"([01])\.(.+)", rest):
            return _prefixed(f"overlap_head.{m.group(1)}.", _UNARY, m.group(2))
        return _prefixed("overlap_head.", ((rf"2\.{_WB}", r"2.\1"),), rest)
    if head == "keypoint_matching":
        return _prefixed("keypoint_matching.", ((r"W", "W"), (r"proj_(q|k)\.weight", r"proj_\1.weight")), rest)
    if head == "corres_embedding":
        return _prefixed("keypoint_matching.feature.", _UNARY, rest)
    if head == "consistency_filter":
        return _prefixed("inlier_filter.", _FILTER, rest)
    if head == "descriptor":
        return _prefixed("fine_matching.proj.", ((_WB, r"\1"),), rest)
    if head == "fine_matching":
        return _prefixed("fine_matching.", ((r"W", "W"),), rest)
    return None


def _unused_pattern(key: str) -> str | None:
    return next((p for p, rx in _UNUSED_RE if rx.fullmatch(key)), None)


# ---------------------------------------------------------------------------------------------------------
# converting


def _sizes(state: Mapping[str, Tensor], info: _FileInfo) -> dict[str, int]:
    """The sizes of the authors' configuration that the file's shapes reveal, by pcreg option."""
    def dim(key: str, axis: int) -> int | None:
        t = state.get(key)
        return int(t.shape[axis]) if t is not None and t.ndim > axis else None

    decoders = [int(m.group(1)) for k in state if (m := re.match(r"backbone\.decoder\.(\d+)\.", k))]
    counts = {
        "coarse.num_blocks": {m.group(1) for k in state
                              if (m := re.match(rf"{info.root}\.self_attentions\.(\d+)\.", k))},
        "keypoints.filter_layers": {m.group(1) for k in state
                                    if (m := re.match(r"consistency_filter\.mlps\.(\d+)\.", k))},
    }
    out = {
        "backbone.init_dim": dim("backbone.encoder1_1.KPConv.weights", 2),
        "backbone.kernel_size": dim("backbone.encoder1_1.KPConv.weights", 0),
        "backbone.output_dim": dim(f"backbone.decoder.{max(decoders)}.unary.mlp.weight", 0) if decoders else None,
        "coarse.d_model": dim(f"{info.root}.in_proj1.weight", 0),
        "coarse.coarse_dim": dim("out_proj.weight", 0),
        "keypoints.embed_dim": dim("backbone.detector.convs.0.mlp.weight", 0),
        "keypoints.descriptor_dim": dim("backbone.desc_extractor.mlp.1.mlp.weight", 0),
        "fine.descriptor_dim": dim("descriptor.weight", 0),
        **{k: len(v) or None for k, v in counts.items()},
    }
    return {k: v for k, v in out.items() if v is not None}


def _size_hint(state: Mapping[str, Tensor], info: _FileInfo, config: MTPCRConfig) -> str:
    diffs = []
    for path, value in _sizes(state, info).items():
        section, field = path.split(".")
        mine = getattr(getattr(config, section), field)
        if mine != value:
            diffs.append((path, value, mine))
    base = info.preset or ("3dmatch" if info.network == "mtpcr" else "cast-3dmatch")
    if not diffs:
        return ("the file's sizes agree with the configuration's where they show: a file of a modified network, "
                "or a KITTI checkpoint with a 3DMatch preset?")
    shown = ", ".join(f"{p}={v} (configuration: {m})" for p, v, m in diffs)
    args = ", ".join(f"{p.replace('.', '__')}={v}" for p, v, _ in diffs)
    return (f"the checkpoint was trained with other sizes: {shown}; use MTPCRConfig.preset({base!r}, {args}) "
            f"(coarse.num_heads does not show in the shapes: set the authors' value too)")


def _check_div_term(state: Mapping[str, Tensor], info: _FileInfo, config: MTPCRConfig) -> None:
    key = f"{info.root}.embed.embedding.div_term"
    if info.network != "cast" or key not in state:
        return
    d = config.coarse.d_model
    t = state[key]
    expected = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    if tuple(t.shape) != tuple(expected.shape) or not torch.allclose(t.detach().cpu().float(), expected,
                                                                      rtol=1e-5, atol=1e-7):
        raise ValueError(f"{key!r} (shape {tuple(t.shape)}) is not the sinusoid frequencies exp(-2i ln(1e4) / d) of "
                         f"d = coarse.d_model = {d} that pcreg computes: the file's embedding differs from the "
                         f"authors' code (or coarse.d_model is wrong), so it cannot be reproduced")


def _convert(state: Mapping[str, Tensor], config: MTPCRConfig, info: _FileInfo,
             target: Mapping[str, Tensor]) -> dict[str, Tensor]:
    stages = config.backbone.num_stages
    mapped: dict[str, str] = {}  # pcreg key -> authors' key
    unexpected = []
    for key in state:
        if _unused_pattern(key) is not None:
            continue
        new = _map_key(key, info, stages)
        if new is None or new not in target:
            unexpected.append(key)
        elif new in mapped:
            raise ValueError(f"the checkpoint's keys {mapped[new]!r} and {key!r} both map to pcreg's {new!r}")
        else:
            mapped[new] = key
    missing = [k for k in target if k not in mapped]
    if unexpected or missing:
        parts = []
        if unexpected:
            parts.append(f"{len(unexpected)} tensor(s) of the checkpoint have no pcreg counterpart and are not "
                         f"unused by design: {_shown(unexpected)}")
        if missing:
            parts.append(f"{len(missing)} tensor(s) of pcreg's network get no value from it: {_shown(missing)}")
        raise ValueError("; ".join(parts) + f". Likely cause: {_size_hint(state, info, config)}")
    mismatched = [(k, mapped[k]) for k in target if tuple(state[mapped[k]].shape) != tuple(target[k].shape)]
    if mismatched:
        shown = ", ".join(f"{u!r} {tuple(state[u].shape)} -> {k!r} {tuple(target[k].shape)}"
                          for k, u in mismatched[:_SHOW])
        more = f" and {len(mismatched) - _SHOW} more" if len(mismatched) > _SHOW else ""
        raise ValueError(f"{len(mismatched)} shape mismatch(es) (checkpoint -> pcreg): {shown}{more}. Likely cause: "
                         f"{_size_hint(state, info, config)}")
    _check_div_term(state, info, config)
    out: dict[str, Tensor] = {}
    nonfinite = []
    for k, ref in target.items():
        v = state[mapped[k]].detach()
        if v.dtype.is_complex or v.dtype == torch.bool:
            raise ValueError(f"{mapped[k]!r} is {v.dtype}, not a real number type: it cannot become pcreg's "
                             f"{ref.dtype} {k!r}; the file is damaged or of another network")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            nonfinite.append(mapped[k])
        out[k] = v.to(dtype=ref.dtype)
    if nonfinite:
        raise ValueError(f"{len(nonfinite)} tensor(s) of the checkpoint hold NaN or inf: {_shown(nonfinite)}; a "
                         f"diverged training run or a damaged file: use another checkpoint")
    return out


def _build(config: MTPCRConfig) -> MTPCR:
    with torch.random.fork_rng(devices=[]):  # the initial weights are replaced: keep the caller's generator
        return MTPCR(config)


def convert_upstream_state_dict(state: Mapping[str, Tensor], config: MTPCRConfig | str) -> dict[str, Tensor]:
    """The authors' state dict under the keys of ``MTPCR(config)``, ready for ``load_state_dict(strict=True)``.

    Every key of ``state`` is either mapped by the rules of the module docstring or matches
    :data:`UNUSED_BY_DESIGN`; every tensor of ``MTPCR(config)`` gets exactly one value; the values are the
    checkpoint's, cast to the dtype of the pcreg tensor (they may share memory with ``state``).

    Args:
        state: the authors' state dict (from :func:`read_upstream_checkpoint`).
        config: an upstream-exact :class:`~pcreg.models.MTPCRConfig` or the name of one of
            :data:`UPSTREAM_PRESETS` (sizes may differ from the preset: they must be the checkpoint's).

    Returns:
        ``{pcreg key: tensor}`` in the order of ``MTPCR(config).state_dict()``.

    Shape:
        - Output: each tensor has the shape of its pcreg counterpart, which equals the authors' shape.

    Raises:
        TypeError: ``state`` is not a mapping of str to tensors, ``config`` not a configuration.
        ValueError: each naming the keys and the fix: a file of another network (GeoTransformer, pcreg's
            own), an MT-PCR file for a CAST configuration or the other way round, a KITTI file for a 3DMatch
            configuration or the other way round, a configuration that is not upstream-exact; keys without a
            counterpart (the first few and the count), shape mismatches (key, both shapes, likely cause),
            non-finite values.

    Examples:
        >>> convert_upstream_state_dict({"transformer.in_proj.weight": None}, "cast-3dmatch")
        Traceback (most recent call last):
          ...
        TypeError: state must map str keys to tensors; 'transformer.in_proj.weight' holds a NoneType
    """
    state = _check_state(state)
    config = _as_config(config)
    info = _identify(state)
    _check_fit(info, config, state)
    return _convert(state, config, info, _build(config).state_dict())


def _check_state(state: Any) -> dict[str, Tensor]:
    if not isinstance(state, Mapping):
        raise TypeError(f"state must be a state dict (a mapping of str to tensors), got {type(state).__name__}")
    if "model" in state and isinstance(state["model"], Mapping):
        raise TypeError("state is a whole checkpoint (it has a 'model' entry): pass its 'model' entry, or read the "
                        "file with read_upstream_checkpoint(path)")
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, Tensor):
            raise TypeError(f"state must map str keys to tensors; {k!r} holds a {type(v).__name__}")
    if not state:
        raise ValueError("state is empty: an authors' state dict has hundreds of tensors")
    return dict(state)


def load_upstream(path: str | os.PathLike, preset: MTPCRConfig | str = "3dmatch", *, device: Any = "cpu",
                  dtype: torch.dtype | None = None) -> MTPCR:
    """The :class:`~pcreg.models.MTPCR` network of an authors' checkpoint, loaded strictly, in eval mode.

    Reads the file (:func:`read_upstream_checkpoint`), checks that ``preset`` fits it, builds
    ``MTPCR(preset)``, converts the state dict (:func:`convert_upstream_state_dict`) and loads it with
    ``load_state_dict(strict=True)``.

    Args:
        path: the checkpoint (``.pth`` / ``.pth.tar``).
        preset: one of :data:`UPSTREAM_PRESETS` (``"3dmatch"``, ``"kitti"``, ``"cast-3dmatch"``,
            ``"cast-kitti"``) or an upstream-exact :class:`~pcreg.models.MTPCRConfig`.
        device: where the network goes.
        dtype: the network's floating-point dtype (None: torch's default, float32 like the authors' files;
            ``torch.float64`` keeps float32 values exactly).

    Returns:
        the network, in eval mode.

    Shape:
        - see :class:`~pcreg.models.MTPCR`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unreadable file or one that needs unpickling (see :func:`read_upstream_checkpoint`), a
            file that ``preset`` does not fit (see :func:`convert_upstream_state_dict`); each names the file.

    Examples:
        >>> load_upstream("no-such-file.pth.tar", "cast-3dmatch")
        Traceback (most recent call last):
          ...
        FileNotFoundError: no upstream checkpoint at 'no-such-file.pth.tar'
    """
    config = _as_config(preset, "preset")
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating-point torch.dtype (torch.float32, torch.float64) or None, got "
                        f"{dtype!r}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device: {device!r} is not a torch device ('cpu', 'cuda', 'cuda:0', ...)") from exc
    state = read_upstream_checkpoint(path)
    name = _label(path)
    try:
        info = _identify(state)
        _check_fit(info, config, state)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    model = _build(config)
    if dtype is not None:
        model = model.to(dtype)
    try:
        converted = _convert(state, config, info, model.state_dict())
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    model.load_state_dict(converted, strict=True)
    return model.to(device).eval()
