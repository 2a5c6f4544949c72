"""Render pages of the built documentation site to PNG, to look at them as a reader would.

Build the site first (``mkdocs build``, into ``site/``), then::

    python scripts/screenshot_docs.py                       # landing page and tutorial 1
    python scripts/screenshot_docs.py tutorials/plot_2_nuclei_labels/ how-it-works/ -o shots/

Serves ``site/`` on a free local port and runs headless Chromium (``apt-get install -y
chromium``) on each page.  Equations are typeset by MathJax from a CDN: without network they
show as their LaTeX source, unless ``--mathjax DIR`` names a local MathJax 3 (the ``package``
folder of ``npm pack mathjax@3``), which is then served in the CDN's place.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import shutil
import socketserver
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PAGES = ("", "tutorials/plot_1_one_cell/")
MATHJAX_CDN = "https://cdn.jsdelivr.net/npm/mathjax@3/"


def _with_local_mathjax(site: Path, mathjax: Path, tmp: Path) -> Path:
    """A copy of the site whose pages load MathJax from ``/_mathjax/`` (a copy of ``mathjax``)."""
    copy = tmp / "site"
    shutil.copytree(site, copy)
    shutil.copytree(mathjax, copy / "_mathjax")
    for page in copy.rglob("*.html"):
        text = page.read_text(encoding="utf-8")
        if MATHJAX_CDN in text:
            page.write_text(text.replace(MATHJAX_CDN, "/_mathjax/"), encoding="utf-8")
    return copy


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args) -> None:  # noqa: A002 (the base class's name)
        pass


def _browser() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    raise SystemExit("no Chromium found: apt-get install -y chromium")


def _shoot(browser: str, url: str, out: Path, width: int, height: int) -> None:
    cmd = [
        browser,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        f"--window-size={width},{height}",
        "--virtual-time-budget=8000",
        f"--screenshot={out}",
        url,
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if not out.exists():
        raise SystemExit(f"Chromium wrote no screenshot of {url}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pages", nargs="*", default=list(DEFAULT_PAGES), help="paths in the site")
    ap.add_argument("--site", default=str(ROOT / "site"), help="built site (default: site/)")
    ap.add_argument("-o", "--output", default="docs-screenshots", help="folder for the PNGs")
    ap.add_argument("--width", type=int, default=1280, help="window width in px")
    ap.add_argument("--height", type=int, default=2400, help="window height in px")
    ap.add_argument("--mathjax", help="a local MathJax 3 folder (default: the CDN)")
    args = ap.parse_args(argv)
    site = Path(args.site)
    if not (site / "index.html").exists():
        raise SystemExit(f"{site} holds no built site: run `mkdocs build` first")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        if args.mathjax:
            site = _with_local_mathjax(site, Path(args.mathjax), Path(tmp))
        _serve_and_shoot(site, args.pages, out, args.width, args.height)
    return 0


def _serve_and_shoot(site: Path, pages, out: Path, width: int, height: int) -> None:
    handler = functools.partial(_QuietHandler, directory=str(site))
    with socketserver.TCPServer(("127.0.0.1", 0), handler) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            base = f"http://127.0.0.1:{server.server_address[1]}/"
            browser = _browser()
            for page in pages:
                name = page.strip("/").replace("/", "_") or "index"
                path = out / f"{name}.png"
                _shoot(browser, base + page, path, width, height)
                print(f"wrote {path}")
        finally:
            server.shutdown()


if __name__ == "__main__":
    sys.exit(main())
