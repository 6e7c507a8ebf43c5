"""Run ``raymvs reconstruct`` on an MVSNet scene with a fake predictor that blocks on its second
view, so a test can stop the process at a known point (tests/test_reliability.py).

    python _stop_driver.py SCENE OUT.ply MARKER {python|native|none}

``python``: the predictor sleeps in Python (a signal is handled at once); ``native``: it blocks
inside a C call that the signal does not interrupt (SA_RESTART), as a long pycolmap step does,
so only the stop-signal watcher can end the run; ``none``: no blocking (the resumed run).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _pipeline_helpers import PlanePredictor  # noqa: E402

from raymvs_cli.cli import main  # noqa: E402
from raymvs_cli.mvs import predictor as predictor_stage  # noqa: E402


def blocking_predictor(marker: Path, mode: str):
    plane = PlanePredictor([0, 0, 1], 5)

    def predict(*args, **kwargs):
        if len(plane.calls) == 1 and mode != "none":  # the second view
            marker.write_text("blocked\n")
            if mode == "native":
                for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
                    signal.siginterrupt(s, False)  # the read below restarts after a signal
                r, _ = os.pipe()
                ctypes.CDLL(None, use_errno=True).read(r, ctypes.create_string_buffer(1), 1)
            else:
                time.sleep(120)
        return plane(*args, **kwargs)

    return predict


if __name__ == "__main__":
    scene, out, marker, mode = sys.argv[1:5]
    predictor_stage.default_predictor = lambda weights, device, **kw: blocking_predictor(
        Path(marker), mode
    )
    main(["-q", "reconstruct", "--mvsnet-scene", scene, out, "--set", "save_png=false"])
