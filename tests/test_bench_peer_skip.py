"""The peer benchmark runs without the peer's code: it says why and exits 0 (benchmarks/bench_rasterizer_peer.py)."""

import os
import subprocess
import sys

from conftest import REPO


def test_the_peer_benchmark_skips_cleanly_without_the_peer(tmp_path):
    script = REPO / "benchmarks" / "bench_rasterizer_peer.py"
    env = {k: v for k, v in os.environ.items() if k != "GSPLAT_PYTORCH_PATH"}
    for args, reason in (([], "no peer given"), (["--peer", str(tmp_path)], "holds no gsplat/rasterize.py")):
        result = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, env=env)
        assert result.returncode == 0 and result.stdout.startswith("skip:") and reason in result.stdout, (
            result.stdout + result.stderr
        )
