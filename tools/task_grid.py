"""Before-and-after picture of two task benches on the same seeds, for the README.

A row per category, and for each of its first seeds three panels: the run's first frame, the
last frame of the run in BEFORE and the last frame of the run in AFTER (the scene at rest after
the last motion). A green bar under a last frame whose run reached its goal, a red one under a
run that did not, a grey panel where BEFORE has no such run.

    python tools/task_grid.py BEFORE AFTER docs/task-grid.jpg [--seeds 3] [--categories a,b]

BEFORE and AFTER are `agdo bench task --out` folders (or several BEFORE folders joined by
commas, the first that has a run wins); runs are read from their `runs/CATEGORY-SEED` folders.
"""

import argparse
import json
import re
from pathlib import Path

from PIL import Image, ImageDraw

SIDE = 200
BAR = 8
# White space between one seed's three panels and the next, and between rows.
GAP = 6
GREEN, RED, GREY = (40, 170, 60), (200, 40, 40), (90, 90, 90)


def reached(run: Path) -> bool:
    """Whether the run succeeded and its goal was reached (a run that never finished did not)."""
    events = [json.loads(line) for line in (run / "record.jsonl").read_text().splitlines() if line.strip()]
    finished = [e for e in events if e.get("event") == "run_finished"]
    scored = [e for e in events if e.get("event") == "scored"]
    return bool(finished) and finished[-1].get("outcome") == "succeeded" and bool(scored) and scored[-1].get("success") is True


def frame(run: Path, last: bool) -> Image.Image | None:
    ids = sorted(int(p.name) for p in (run / "frames").iterdir() if p.name.isdigit())
    if not ids:
        return None
    im = Image.open(run / "frames" / str(ids[-1] if last else ids[0]) / "rgb.png").convert("RGB")
    im.thumbnail((SIDE, SIDE))
    return im


def barred(im: Image.Image, colour: tuple[int, int, int]) -> Image.Image:
    im = im.copy()
    ImageDraw.Draw(im).rectangle([0, im.height - BAR, im.width, im.height], fill=colour)
    return im


def runs_of(top: Path) -> dict[str, dict[int, Path]]:
    out: dict[str, dict[int, Path]] = {}
    for p in sorted((top / "runs").iterdir()):
        m = re.fullmatch(r"(.+)-(\d+)", p.name)
        if m and p.is_dir() and (p / "record.jsonl").exists():
            out.setdefault(m.group(1), {})[int(m.group(2))] = p
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", help="bench folder(s) before, comma-separated")
    ap.add_argument("after", help="bench folder after")
    ap.add_argument("out", help="picture to write (.jpg)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per category shown")
    ap.add_argument("--categories", default="", help="comma-separated categories (default: all in AFTER)")
    a = ap.parse_args()
    after = runs_of(Path(a.after))
    before: dict[str, dict[int, Path]] = {}
    for top in reversed(a.before.split(",")):
        for c, seeds in runs_of(Path(top)).items():
            before.setdefault(c, {}).update(seeds)
    cats = [c for c in a.categories.split(",") if c] or sorted(after, key=str.lower)
    rows = []
    for c in cats:
        panels: list[list[Image.Image]] = []
        for seed in sorted(after.get(c, {}))[: a.seeds]:
            run = after[c][seed]
            first, last = frame(run, False), frame(run, True)
            if first is None or last is None:
                continue
            old = before.get(c, {}).get(seed)
            old_last = frame(old, True) if old else None
            if old_last is None:
                old_panel = Image.new("RGB", last.size, GREY)
            else:
                old_panel = barred(old_last, GREEN if reached(old) else RED)
            panels.append([first, old_panel, barred(last, GREEN if reached(run) else RED)])
        if panels:
            width = sum(p.width for t in panels for p in t) + GAP * (len(panels) - 1)
            row = Image.new("RGB", (width, max(p.height for t in panels for p in t) + GAP), (255, 255, 255))
            x = 0
            for t in panels:
                for p in t:
                    row.paste(p, (x, 0))
                    x += p.width
                x += GAP
            rows.append(row)
    if not rows:
        raise SystemExit(f"no runs with frames in {a.after}")
    grid = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows)), (255, 255, 255))
    y = 0
    for r in rows:
        grid.paste(r, (0, y))
        y += r.height
    grid.save(a.out, quality=80)
    print(f"{a.out}: {len(rows)} rows, {grid.width}x{grid.height}")


if __name__ == "__main__":
    main()
