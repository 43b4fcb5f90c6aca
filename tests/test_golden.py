"""The golden run: a tiny training's numbers are pinned per CODE_VERSION, so an edit that changes
results without bumping CODE_VERSION fails (issue 23).

The run is a real ``ncactl train`` in a child process under the portable mode
(``ncactl.machine.PORTABLE_KERNELS``: MKL and oneDNN on their AVX2 code paths), which gave the same
bytes whether ATen ran its AVX2 or its AVX-512 kernels on an Intel Xeon (README, reproducibility),
but other bytes on an AMD EPYC (session 23): hashes are recorded per CPU vendor. It covers
implicit and explicit pre-training, DDQN, the ES and validation. A CPU without AVX2 cannot run the
portable mode, and a vendor with no hash recorded for this code version cannot be checked: the
test skips there, saying so (and printing the hash to record).
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from ncactl.machine import PORTABLE_KERNELS, cpu_vendor, isa_flags
from ncactl.specs import deep_merge
from ncactl.store import CODE_VERSION, Store
from tests.test_protocol import CHILD_ENV, NCACTL, TINY_FILE

GOLDEN_FILE = deep_merge(TINY_FILE, {
    "variants": {"implicit-ddqn": {"pretrain": {"method": "implicit"}, "control": "ddqn"},
                 "explicit-es": {"pretrain": {"method": "explicit"}, "control": "es"}},
    "experiments": {"golden": {"variants": ["implicit-ddqn", "explicit-es"]}},
})

GOLDEN = {
    # (CODE_VERSION, torch version, CPU vendor): sha256 of the metrics and evals of every run folder
    ("0.3.0", "2.13.0", "GenuineIntel"): "2e2badfb5cd0f63bb9598b1a9a4152ec76d88de03ed1b43ed07152983f9c49f6",
    ("0.4.0", "2.13.0", "GenuineIntel"): "f5cc8e625d6e1915dabb292738d334322a2a0ae06f6f6006d295cad72d6d8cf5",
    ("0.4.0", "2.13.0", "AuthenticAMD"): "2f28a7e3fce87b1af5135bdcfa1ed3c6918649a7afd37a460cf3257a7f44bf7c",
}


def golden_digest(tmp_path: Path, extra_env: dict[str, str] | None = None) -> str:
    """Train the golden experiment in a child process (portable mode) and hash what it stored."""
    spec_file = tmp_path / "golden.yaml"
    spec_file.write_text(yaml.safe_dump(GOLDEN_FILE))
    results = tmp_path / "results"
    env = {**CHILD_ENV, **PORTABLE_KERNELS, **(extra_env or {})}
    done = subprocess.run([*NCACTL, "train", "golden", "--experiments", str(spec_file), "--results", str(results),
                           "--seed", "0", "--no-mlflow", "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    digest = hashlib.sha256()
    folders = Store(results).run_folders()
    assert len(folders) == 2
    for folder in folders:
        for name in ("metrics.parquet", "evals.parquet"):
            frame = pq.read_table(folder / name).to_pandas()
            digest.update(pd.util.hash_pandas_object(frame, index=False).values.tobytes())
    return digest.hexdigest()


def test_a_tiny_run_gives_the_recorded_numbers_unless_code_version_was_bumped(tmp_path: Path) -> None:
    if platform.machine() not in ("x86_64", "AMD64") or "avx2" not in isa_flags():
        pytest.skip(f"the portable mode needs an x86-64 CPU with AVX2; this is {platform.machine()} "
                    f"with {isa_flags() or 'no AVX'}")
    version = torch.__version__.split("+")[0]
    digest = golden_digest(tmp_path)
    key = (CODE_VERSION, version, cpu_vendor())
    if key not in GOLDEN:
        recorded = sorted(f"torch {torch_version} on {vendor}" for code, torch_version, vendor in GOLDEN
                          if code == CODE_VERSION)
        if recorded:
            pytest.skip(f"no golden hash for torch {version} on {cpu_vendor()} (recorded for {', '.join(recorded)}); "
                        f"here the run gives {digest}: record it as {key!r} in tests/test_golden.py")
        pytest.fail(f"CODE_VERSION {CODE_VERSION} has no golden hash: add {key!r}: {digest!r} to GOLDEN "
                    "in tests/test_golden.py")
    assert digest == GOLDEN[key], (
        "the tiny run's numbers changed but CODE_VERSION did not: bump CODE_VERSION in ncactl/store.py "
        "(and PRETRAIN_CODE_VERSION if pre-trained weights changed), then record the new hash "
        f"{digest} for {key!r} in tests/test_golden.py (and run the test on the other CPU vendors "
        "recorded, or remove their stale hashes)")
