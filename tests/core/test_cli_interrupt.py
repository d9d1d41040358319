"""Ctrl-C in a command line without a handling of its own: one line and exit code 130, no traceback."""
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_ctrl_c_during_register_is_one_line(synth_dir, tmp_path):
    scan = synth_dir / "0000" / "mesh-f00000.obj"
    command = [sys.executable, "-m", "core", "register", "--scan", str(scan), "--out", str(tmp_path / "body.obj")]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    # Ctrl-C's default handling in the child even where this run inherited SIGINT ignored (a
    # shell starts background jobs so): Python then installs no KeyboardInterrupt handler.
    process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = process.stdout.readline()  # the registration's first progress line: it is working
    process.send_signal(signal.SIGINT)
    output = first + process.communicate(timeout=120)[0]
    assert process.returncode == 130, output
    assert "register: interrupted" in output and "Traceback" not in output
    assert not (tmp_path / "body.obj").exists()
