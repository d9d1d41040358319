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


TRIP_DURING_TRIMESH_IMPORT = """
import os, signal, sys

class CtrlCDuringTrimeshPath:  # Ctrl-C as trimesh imports trimesh.path, inside its except BaseException
    def find_spec(self, name, path=None, target=None):
        if name == "trimesh.path":
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, CtrlCDuringTrimeshPath())
from core.trimesh_loader import load_trimesh
try:
    load_trimesh()
except KeyboardInterrupt:
    print("interrupted; trimesh.path is a", type(sys.modules["trimesh"].path).__name__)
else:
    print("ran on")
"""


def test_ctrl_c_while_trimesh_imports_is_not_swallowed():
    """trimesh catches BaseException around its optional imports: Ctrl-C during its first import
    (about a second, at the start of most commands) was lost and the command ran on. Now it
    interrupts once the import is done, and trimesh is whole."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-c", TRIP_DURING_TRIMESH_IMPORT], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=120,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert result.stdout.strip() == "interrupted; trimesh.path is a module", result.stdout + result.stderr
