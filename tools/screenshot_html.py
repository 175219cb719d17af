"""Render an HTML file (e.g. a ``crfstereo table`` report.html) to PNG with headless Chromium.

    python tools/screenshot_html.py table-output/report.html docs/images/report.png \
        [--width 1400 --height 2400] [--chromium /usr/bin/chromium]

Chromium is Debian's package ``chromium`` (``apt-get install chromium``); it is not a
dependency of crfstereo. The flags keep it off the network (this machine has none).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("html", type=Path)
    parser.add_argument("png", type=Path)
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=2400)
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = parser.parse_args()
    if not args.html.is_file():
        raise SystemExit(f"no such HTML file: {args.html}")
    args.png.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as profile:
        command = [
            args.chromium,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            f"--user-data-dir={profile}",
            f"--window-size={args.width},{args.height}",
            f"--screenshot={args.png.resolve()}",
            args.html.resolve().as_uri(),
        ]
        subprocess.run(command, check=True, capture_output=True, timeout=120)
    if not args.png.is_file():
        raise SystemExit(f"chromium wrote no screenshot to {args.png}")
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
