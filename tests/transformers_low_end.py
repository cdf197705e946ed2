"""Run tests again under the low end of the supported transformers range (5.5.4, installed
by `.ci/run` into `.ci/transformers-5.5.4`), in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

LOW_END = Path(__file__).resolve().parents[1] / ".ci" / "transformers-5.5.4"

needs_low_end = pytest.mark.skipif(
    not LOW_END.is_dir(), reason=f"the low end of the transformers range is not installed at "
    f"{LOW_END} (.ci/run installs it with pip install --target)")


def run_under_low_end(test_file: str, selection: str, tmp_path: Path) -> None:
    """`pytest test_file -k selection` under transformers 5.5.4. The `kernels` package the
    high end installs is hidden there: 5.5.4 cannot build its kernel table with it. Plugin
    autoload is off: the high end's huggingface_hub declares a pytest plugin that the low end's
    huggingface_hub, first on the path, does not have."""
    shadow = tmp_path / "shadow" / "kernels"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('hidden from transformers 5.5.4')\n")
    path = os.pathsep.join([str(shadow.parent), str(LOW_END), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path, "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           test_file, "-k", selection], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "passed" in proc.stdout and "skipped" not in proc.stdout.splitlines()[-1], \
        proc.stdout[-1000:]
    version = subprocess.run([sys.executable, "-c", "import transformers; "
                              "print(transformers.__version__)"], env=env, capture_output=True,
                             text=True).stdout.strip()
    assert version == "5.5.4", version
