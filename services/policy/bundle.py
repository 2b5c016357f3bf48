"""Policy bundles (docs/architecture.md §6): one safetensors file per version, and the `models/` registry.

A bundle file is plain safetensors: the weights, plus one JSON document under the
`__metadata__` key `usv_fleet_policy` holding the agent variant, its `AgentConfig`, the
feature-spec id it expects, training provenance, the evaluation card and a SHA-256 of the
weights. Loading parses JSON and raw tensors only — nothing in the file is ever executed.
Every way a bundle can be unusable raises `BundleError`; a failed load builds nothing and
touches nothing already loaded.

The registry is a folder (`models/` by default) holding `<name>@<version>.safetensors`
files and `manifest.json` listing them; references read `name@3`, `name@latest` or `name`.
`Registry.load` loads only bundles the manifest lists, and only when the file's SHA-256 is the
manifest's; a path to a bundle file is taken only with `allow_files=True` (an operator's own
command line, e.g. `python -m services.policy --allow-bundle-files`; never a network request).

ONNX export cache: `Registry.onnx` gives a bundle's ONNX graph (what a vessel's policy process
runs, without torch). The export lies beside the bundle (`<name>@<N>.onnx`) with a record
(`<name>@<N>.onnx.json`: the SHA-256 of the bundle it was made from and of its own bytes). It is
used only when both match (the bundle's against the manifest's, which vouches for the bundle
itself); otherwise it is exported again (this needs torch) and rewritten: the first load with
`--runtime onnx` makes it, every later one (a restart, the other vessels) reads it.
Reading, verifying and serving a cached export needs no torch: torch is imported only to build
an agent or export one.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from safetensors import SafetensorError, safe_open

if TYPE_CHECKING:
    import torch
    from torch import nn

log = logging.getLogger("policy.bundle")

FORMAT = "usv-fleet-policy-bundle"
FORMAT_VERSION = 1
META_KEY = "usv_fleet_policy"
SUFFIX = ".safetensors"
DEFAULT_ROOT = Path(__file__).resolve().parents[2] / "models"
_NAME = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
MAX_BUNDLE_BYTES = 512 * 1024 * 1024  # a policy is a few MB; anything near this is not one
ONNX_SUFFIX = ".onnx"
EXPORT_FORMAT = "usv-fleet-onnx-export-1"
"""Written in every export record; change it when `onnx_runtime.export_onnx` changes what it produces (old exports are redone)."""


class BundleError(Exception):
    """A policy bundle could not be found, read, verified or matched to the running vessel."""


@dataclass
class LoadedBundle:
    """A verified, ready agent (eval mode) and the bundle's JSON header."""

    ref: str
    agent: nn.Module
    header: dict
    path: Path

    @property
    def feature_spec(self) -> str:
        return self.header["feature_spec"]


@dataclass
class OnnxExport:
    """A bundle's ONNX graph (`onnx_runtime.export_onnx`) with the bundle's name and header."""

    ref: str
    model: bytes
    header: dict
    cached: bool
    """True when it came verified from the cache beside the bundle, False when exported just now."""

    @property
    def feature_spec(self) -> str:
        return self.header["feature_spec"]


# ----------------------------------------------------------------------------- one file


def _weights_digest(tensors: dict[str, torch.Tensor]) -> str:
    import torch

    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def bundle_bytes(
    agent: nn.Module,
    name: str,
    version: int,
    feature_spec: str | None = None,
    provenance: dict | None = None,
    eval_card: dict | None = None,
) -> bytes:
    """Serialise an agent built by `build_agent` into the bytes of one bundle file."""
    from safetensors.torch import save as st_save

    check_name(name)
    cfg = agent.cfg
    spec = cfg.feature_spec if feature_spec is None else feature_spec
    tensors = {k: v.detach().contiguous().cpu() for k, v in agent.state_dict().items()}
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "version": int(version),
        "variant": agent.variant,
        "config": {**cfg.to_dict(), "feature_spec": spec},
        "feature_spec": spec,
        "provenance": provenance or {},
        "eval_card": eval_card or {},
        "created_unix_s": time.time(),
        "weights_sha256": _weights_digest(tensors),
    }
    return st_save(tensors, metadata={META_KEY: json.dumps(header, sort_keys=True)})


def save_bundle(path: str | Path, agent: nn.Module, name: str, version: int, **kw) -> Path:
    """Write one bundle file atomically (temp file + rename); returns the path."""
    path = Path(path)
    data = bundle_bytes(agent, name, version, **kw)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, data)
    return path


def read_header(path: str | Path) -> dict:
    """The bundle's JSON header without loading weights; raises BundleError."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"policy bundle {path} does not exist")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise BundleError(f"{path} is not a readable safetensors file ({exc}); re-export or re-copy the bundle") from exc
    return _parse_header(path, meta)


def _parse_header(path: Path, meta: dict) -> dict:
    raw = meta.get(META_KEY)
    if raw is None:
        raise BundleError(f"{path} is a safetensors file but not a policy bundle (no {META_KEY!r} header)")
    try:
        header = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: bundle header is not valid JSON ({exc})") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise BundleError(f"{path}: header format is {header.get('format') if isinstance(header, dict) else header!r}, need {FORMAT!r}")
    if header.get("format_version") != FORMAT_VERSION:
        raise BundleError(f"{path}: bundle format version {header.get('format_version')}, this build reads {FORMAT_VERSION}")
    for key in ("name", "version", "variant", "config", "feature_spec", "weights_sha256"):
        if key not in header:
            raise BundleError(f"{path}: bundle header lacks {key!r}")
    return header


def load_bundle(path: str | Path, expect_feature_spec: str | None = None, ref: str | None = None) -> LoadedBundle:
    """Read, verify and build the agent of one bundle file; raises BundleError, never half-loads.

    With `expect_feature_spec`, a bundle trained on another feature spec is refused.
    """
    from safetensors.torch import load as st_load

    from services.policy.model import AgentConfig, build_agent

    path = Path(path)
    if not path.is_file():
        raise BundleError(f"policy bundle {path} does not exist")
    size = path.stat().st_size
    if size > MAX_BUNDLE_BYTES:
        raise BundleError(f"{path} is {size} bytes, more than any policy bundle ({MAX_BUNDLE_BYTES})")
    data = path.read_bytes()
    try:
        header_len = int.from_bytes(data[:8], "little")
        if len(data) < 8 or header_len > len(data) - 8:
            raise ValueError(f"file is {len(data)} bytes, its header claims {header_len}")
        meta = json.loads(data[8 : 8 + header_len]).get("__metadata__") or {}
        tensors = st_load(data)
    except (SafetensorError, ValueError, UnicodeDecodeError, AttributeError) as exc:
        raise BundleError(f"{path} is truncated, corrupt or not safetensors ({exc}); re-export or re-copy the bundle") from exc
    header = _parse_header(path, meta)
    if _weights_digest(tensors) != header["weights_sha256"]:
        raise BundleError(f"{path}: weights do not match the header's SHA-256 (corrupt file); re-copy the bundle")
    _check_spec(path, header, expect_feature_spec)
    try:
        cfg = AgentConfig.from_dict(header["config"])
        agent = build_agent(header["variant"], cfg)
        agent.load_state_dict(tensors, strict=True)
    except (ValueError, TypeError, KeyError, RuntimeError) as exc:
        raise BundleError(f"{path}: weights and config do not build a {header.get('variant')!r} agent ({exc})") from exc
    agent.eval()
    for p in agent.parameters():
        p.requires_grad_(False)
    return LoadedBundle(ref=ref or f"{header['name']}@{header['version']}", agent=agent, header=header, path=path)


def _check_spec(path: Path, header: dict, expect_feature_spec: str | None) -> None:
    if expect_feature_spec is not None and header["feature_spec"] != expect_feature_spec:
        raise BundleError(
            f"{path} was trained on feature spec {header['feature_spec']!r}, this vessel's perception produces "
            f"{expect_feature_spec!r}; use a bundle trained on {expect_feature_spec!r}"
        )


def _export(bundle: LoadedBundle) -> bytes:
    from services.policy.onnx_runtime import export_onnx

    try:
        return export_onnx(bundle.agent)
    except Exception as exc:  # noqa: BLE001 - any exporter failure is one refusal
        raise BundleError(f"{bundle.ref}: ONNX export failed ({type(exc).__name__}: {exc}); run with --runtime torch") from exc


def read_export(path: Path, bundle_sha256: str) -> bytes | None:
    """The cached export beside bundle file `path`, or None unless its record names this bundle and its own bytes."""
    cache, record = path.with_suffix(ONNX_SUFFIX), path.with_suffix(ONNX_SUFFIX + ".json")
    try:
        rec = json.loads(record.read_text())
        model = cache.read_bytes()
    except (OSError, ValueError):
        return None
    ok = isinstance(rec, dict) and rec.get("format") == EXPORT_FORMAT and rec.get("bundle_sha256") == bundle_sha256
    return model if ok and rec.get("onnx_sha256") == hashlib.sha256(model).hexdigest() else None


def write_export(path: Path, bundle_sha256: str, model: bytes) -> None:
    """Cache `model` beside bundle file `path`: the graph first, then the record that vouches for it."""
    import torch

    cache, record = path.with_suffix(ONNX_SUFFIX), path.with_suffix(ONNX_SUFFIX + ".json")
    _atomic_write(cache, model)
    rec = {"format": EXPORT_FORMAT, "bundle_sha256": bundle_sha256, "onnx_sha256": hashlib.sha256(model).hexdigest(), "torch": torch.__version__}
    _atomic_write(record, (json.dumps(rec, indent=2, sort_keys=True) + "\n").encode())


def check_name(name: str) -> str:
    if not _NAME.match(name or ""):
        raise BundleError(f"bundle name {name!r} must be lower-case letters, digits, '.', '_' or '-' (like 'ggt-qmix-complex')")
    return name


def parse_ref(ref: str) -> tuple[str, int | None]:
    """`name@3` -> (name, 3); `name@latest` or `name` -> (name, None)."""
    name, _, ver = ref.partition("@")
    check_name(name)
    if ver in ("", "latest"):
        return name, None
    if not ver.isdigit():
        raise BundleError(f"bundle reference {ref!r}: version must be a number or 'latest' (like {name}@3)")
    return name, int(ver)


# ----------------------------------------------------------------------------- registry


class Registry:
    """The `models/` folder: bundle files plus `manifest.json` (list of name, version, file, sha256)."""

    def __init__(self, root: str | Path = DEFAULT_ROOT) -> None:
        self.root = Path(root)

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    def manifest(self) -> dict:
        if not self.manifest_path.exists():
            return {"format": "usv-fleet-policy-manifest", "bundles": []}
        try:
            m = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise BundleError(f"{self.manifest_path} is unreadable ({exc}); restore it from git") from exc
        if not isinstance(m, dict) or not isinstance(m.get("bundles"), list):
            raise BundleError(f"{self.manifest_path} has no 'bundles' list")
        return m

    def list(self, name: str | None = None) -> list[dict]:
        """Manifest entries, sorted by name then version."""
        rows = [r for r in self.manifest()["bundles"] if name is None or r["name"] == name]
        return sorted(rows, key=lambda r: (r["name"], r["version"]))

    def resolve(self, ref: str, allow_files: bool = False) -> tuple[str, Path]:
        """(`name@version`, file) of a reference; a path to a bundle file only with `allow_files`."""
        if ref.endswith(SUFFIX) or "/" in ref:
            if not allow_files:
                raise BundleError(
                    f"bundle reference {ref!r} is a file path; only registry bundles (name@N, listed in {self.manifest_path}) "
                    "are loaded here: publish it into the registry, or start the policy process with --allow-bundle-files"
                )
            if not Path(ref).is_file():
                raise BundleError(f"policy bundle {ref} does not exist")
            header = read_header(ref)
            return f"{header['name']}@{header['version']}", Path(ref)
        name, version = parse_ref(ref)
        rows = self.list(name)
        if not rows:
            known = sorted({r["name"] for r in self.list()})
            raise BundleError(f"no bundle named {name!r} in {self.root}; known: {known or 'none'}")
        if version is None:
            row = rows[-1]
        else:
            match = [r for r in rows if r["version"] == version]
            if not match:
                raise BundleError(f"{name} has no version {version}; versions: {[r['version'] for r in rows]}")
            row = match[0]
        if Path(str(row.get("file", ""))).name != row.get("file"):
            raise BundleError(f"{self.manifest_path}: {name}@{row['version']} names file {row.get('file')!r}, not a file inside {self.root}")
        return f"{name}@{row['version']}", self.root / row["file"]

    def load(self, ref: str, expect_feature_spec: str | None = None, allow_files: bool = False) -> LoadedBundle:
        """Resolve and load; a registry bundle's file must have the manifest's SHA-256.

        A file path (only with `allow_files`) is checked against its own header's weight digest only.
        """
        full, path, _ = self._verified(ref, allow_files)
        return load_bundle(path, expect_feature_spec, ref=full)

    def onnx(self, ref: str, expect_feature_spec: str | None = None, allow_files: bool = False) -> OnnxExport:
        """The bundle's ONNX graph: the verified cached export (no torch), else exported now and cached.

        A file path (only with `allow_files`) is exported in memory, never cached. A registry
        folder that cannot be written keeps working: the export is used and a warning logged.
        """
        full, path, sha = self._verified(ref, allow_files)
        if sha is None:
            bundle = load_bundle(path, expect_feature_spec, ref=full)
            return OnnxExport(full, _export(bundle), bundle.header, cached=False)
        header = read_header(path)
        _check_spec(path, header, expect_feature_spec)
        model = read_export(path, sha)
        if model is not None:
            return OnnxExport(full, model, header, cached=True)
        with self._lock():  # one exporter at a time: the vessels starting together wait, then read its export
            model = read_export(path, sha)
            if model is not None:
                return OnnxExport(full, model, header, cached=True)
            bundle = load_bundle(path, expect_feature_spec, ref=full)
            model = _export(bundle)
            try:
                write_export(path, sha, model)
            except OSError as exc:
                log.warning("%s: could not cache its ONNX export beside it (%s); it is exported again at every start", full, exc)
        return OnnxExport(full, model, bundle.header, cached=False)

    def _verified(self, ref: str, allow_files: bool) -> tuple[str, Path, str | None]:
        """(`name@version`, file, the manifest's SHA-256) of a reference, its file checked against the manifest (None for file paths)."""
        is_file = ref.endswith(SUFFIX) or "/" in ref
        full, path = self.resolve(ref, allow_files)
        if is_file:
            return full, path, None
        row = next((r for r in self.list() if f"{r['name']}@{r['version']}" == full), None)
        if row is None or not row.get("sha256"):
            raise BundleError(f"{full} has no SHA-256 in {self.manifest_path}; re-publish it")
        if not path.is_file():
            raise BundleError(f"policy bundle {path} does not exist (listed in {self.manifest_path}); restore or re-publish it")
        if _file_sha256(path) != row["sha256"]:
            raise BundleError(f"{path} does not match the SHA-256 in {self.manifest_path} (changed or corrupt); re-publish it")
        return full, path, row["sha256"]

    def publish(self, agent: nn.Module, name: str, **kw) -> str:
        """Write the next version of `name` and add it to the manifest; returns `name@version`."""
        check_name(name)
        self.root.mkdir(parents=True, exist_ok=True)
        with self._lock():
            m = self.manifest()
            version = 1 + max((r["version"] for r in m["bundles"] if r["name"] == name), default=0)
            file = f"{name}@{version}{SUFFIX}"
            data = bundle_bytes(agent, name, version, **kw)
            _atomic_write(self.root / file, data)
            header = read_header(self.root / file)
            m["bundles"].append(
                {
                    "name": name,
                    "version": version,
                    "file": file,
                    "sha256": hashlib.sha256(data).hexdigest(),
                    "variant": header["variant"],
                    "feature_spec": header["feature_spec"],
                    "created_unix_s": header["created_unix_s"],
                    "eval_card": header["eval_card"],
                }
            )
            _atomic_write(self.manifest_path, (json.dumps(m, indent=2, sort_keys=True) + "\n").encode())
        return f"{name}@{version}"

    @contextlib.contextmanager
    def _lock(self):
        # lock the folder itself: no lock file left lying in the registry
        fd = os.open(self.root, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
