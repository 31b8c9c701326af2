"""The runtime of a headless mic node or plugin machine (`pip install .`, no `[train]`
extra) works without torch: in a fresh interpreter whose imports of torch, onnx,
onnxscript, stable_baselines3 and gymnasium fail (a sys.meta_path finder), the CLI
imports, `cuas --version`, `cuas capture --help`, `cuas run --help` and `cuas devices`
run, and a classical and an ONNX pipeline (ONNX localizer, ONNX actor policy) are built
and step on audio. The runtime requirements of the package name none of them."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from importlib.metadata import requires
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TRAIN_ONLY = ("torch", "onnx", "onnxscript", "stable_baselines3", "gymnasium")

SCRIPT = r'''
import contextlib, io, json, sys
BLOCKED = set(sys.argv[1].split(","))

class Blocker:
    """Refuse the training-only packages, as on a machine where they are not installed."""
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} blocked: not installed on a runtime-only machine")
        return None

sys.meta_path.insert(0, Blocker())
try:
    import torch  # noqa: F401
    raise SystemExit("the blocker does not block torch")
except ImportError:
    pass

import numpy as np
from cuas import cli

out = {}
def cuas(*argv):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            rc = cli.main(list(argv))
        except SystemExit as exc:  # --help exits through argparse
            rc = exc.code
    return rc, buf.getvalue()

out["version"] = cuas("--version")
out["capture_help"] = cuas("capture", "--help")
out["run_help"] = cuas("run", "--help")
out["devices"] = cuas("devices")

from adapters.arrays import PRESETS
from adapters.types import ArrayGeometry, AudioChunk
from gcs_plugin.acoustic.registry import LocalizerSpec
from gcs_plugin.loop.pipeline import make_pipeline

geom = ArrayGeometry(PRESETS["mmaud-rig"].mic_positions, 48000, "rig1")
rng = np.random.default_rng(0)
steps = {}
for loc, pol in (("classical", "fixed:0.5"), ("onnx", "adaptive")):
    p = make_pipeline(geom, LocalizerSpec(loc), pol, full_scale_pa=20.0)
    n = 0
    for k in range(150):  # 3 s of 20 ms chunks
        data = (0.01 * rng.standard_normal((4, 960))).astype(np.float32)
        n += len(p.push(AudioChunk("rig1", k, 960 * k, 10**18 + k * 20_000_000, 48000, data)))
    steps[f"{loc}+{pol}"] = n
out["steps"] = steps
out["loaded_blocked"] = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print("RESULT " + json.dumps(out))
'''


def test_runtime_requirements_name_no_training_package() -> None:
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower().replace("-", "_") for d in deps}
    assert not names & set(TRAIN_ONLY), names
    installed = [r for r in requires("cuas") or [] if "extra ==" not in r]
    assert installed and not any(re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower()
                                 .replace("-", "_") in TRAIN_ONLY for r in installed), installed


def test_cli_and_pipelines_run_with_torch_and_friends_unimportable() -> None:
    r = subprocess.run([sys.executable, "-c", SCRIPT, ",".join(TRAIN_ONLY)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, r.stdout[-2000:]
    out = json.loads(line[0][len("RESULT "):])
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert out["version"] == [0, f"cuas {version}\n"]
    rc, text = out["capture_help"]
    assert rc == 0 and "--array" in text and "--device" in text
    rc, text = out["run_help"]
    assert rc == 0 and "--config" in text
    rc, text = out["devices"]
    # 0 and a table (or "no input devices"), or 2 where PortAudio itself is not installed
    assert rc == 0 and ("index" in text or "no input devices" in text) or (
        rc == 2 and "PortAudio" in r.stderr), (rc, text, r.stderr[-500:])
    assert out["steps"]["classical+fixed:0.5"] >= 20 and out["steps"]["onnx+adaptive"] >= 20
    assert out["loaded_blocked"] == []
