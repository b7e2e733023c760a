"""Render the README's picture of a recording with the real Rerun viewer, headless.

    python docs/screenshot.py recordings/demo-….rrd      # writes docs/recording.png

Needs a Vulkan driver: on Debian/Ubuntu ``apt-get install mesa-vulkan-drivers``
(lavapipe, a CPU rasterizer). Uses ``rerun.experimental.ViewerClient``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rerun.experimental import ViewerClient

OUT = Path(__file__).resolve().parent / "recording.png"


def main(recording: str) -> None:
    viewer = ViewerClient.spawn(headless=True, port=19985, hide_welcome_screen=True)
    try:
        viewer.open(str(Path(recording).resolve()))
        viewer.set_time("wall_time", play_state="following")
        time.sleep(2)  # let the viewer load and lay out
        viewer.save_screenshot(str(OUT))
        print(f"wrote {OUT}")
    finally:
        viewer.quit()


if __name__ == "__main__":
    main(sys.argv[1])
