"""The vision export, optimised by ONNX Runtime for this machine's CPU once, kept on disk.

ONNX Runtime's full graph optimisation (`ORT_ENABLE_ALL`: the NCHWc convolution layout among
others) is what makes the vision net fast on a CPU, but optimising while a session is built
leaves a peak in a vessel's perception process's RSS (VmHWM) that it never gives back. So the optimised graph
is made once per (export, ONNX Runtime version, CPU) by a short-lived child process
(`python -m services.perception.vision_cache SRC DST`) and cached under
`$USV_FLEET_CACHE` (default `~/.cache/usv-fleet-twin`)/vision/; every vessel then loads it with
optimisation off. The optimised graph is only valid on the CPU it was made for (ONNX Runtime says
so), hence the CPU in the key. Where the cache cannot be written, the caller optimises in process.

A lock file serialises the first build, so sixteen vessels starting at once build it once.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import os
import platform
import subprocess
import sys
from pathlib import Path

CACHE_ENV = "USV_FLEET_CACHE"
"""Folder of machine-specific caches (default `~/.cache/usv-fleet-twin`)."""
BUILD_TIMEOUT_S = 120.0


def cache_dir() -> Path:
    root = os.environ.get(CACHE_ENV) or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "usv-fleet-twin"
    return Path(root) / "vision"


def machine_key() -> str:
    """ONNX Runtime's version and the CPU's model and feature flags: what an optimised graph depends on."""
    import onnxruntime as ort

    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags", "Features")):
                cpu += line
                if line.startswith(("flags", "Features")):
                    break
    except OSError:
        cpu = platform.processor()
    return hashlib.sha256(f"{ort.__version__}|{platform.machine()}|{cpu}".encode()).hexdigest()[:16]


def cached_path(export_sha256: str) -> Path:
    return cache_dir() / f"vision-{export_sha256[:16]}-{machine_key()}.onnx"


def optimised(export: Path, export_sha256: str) -> tuple[Path | None, str]:
    """(the file of the optimised graph of the vision export at `export`, how it was found): built by a
    child process on first use; (None, why) when it cannot be built or stored here."""
    path = cached_path(export_sha256)
    if path.is_file():
        return path, f"optimised graph cached at {path}"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another vessel may be building it right now
            if not path.is_file():
                subprocess.run([sys.executable, "-m", __name__, str(export), str(path)], check=True, capture_output=True, timeout=BUILD_TIMEOUT_S)
        return path, f"optimised graph built and cached at {path}"
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"no optimised-graph cache ({type(exc).__name__}: {exc})"


def build(src: Path, dst: Path) -> None:
    """Optimise `src` fully for this CPU and write it to `dst` atomically."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    tmp = dst.with_suffix(f".tmp.{os.getpid()}")
    opts.optimized_model_filepath = str(tmp)
    ort.InferenceSession(str(src), opts, providers=["CPUExecutionProvider"])
    tmp.replace(dst)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m {__name__}", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="the vision export (ONNX)")
    p.add_argument("dst", type=Path, help="where the optimised graph goes")
    args = p.parse_args(argv)
    build(args.src, args.dst)
    return 0


if __name__ == "__main__":
    sys.exit(main())
