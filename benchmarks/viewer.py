"""The episode viewer: what recording its data costs an episode, how large its files are, and how fast the page
draws in headless Chromium.

Two episodes, each run twice through ``lmmcodrive compare`` (``render.record`` off, then on: the ratio of the
episodes' wall times, from ``cell.json``, is what recording costs, frames and the viewer's round data together),
then ``lmmcodrive view``: the main job's 10-CAV DF episode 1 on the built-in town (600 s cap), and 100 CAVs on
Town10HD (DF, episode 1, demand in proportion for 60 s, 150 s cap; skipped without ../shared/maps). The page is
opened in headless Chromium (Debian's chromium and chromium-driver) and draws frames across the whole episode:
the time per drawn frame (mean, p90; at the map's full view and zoomed on the fleet's centre), the frames per
second that makes, and the frames per second of real playback (requestAnimationFrame at 10x for three seconds).

    python benchmarks/viewer.py [--only gridtown,Town10HD] [--time-cap S] [--frames N] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from _common import print_table, shared_map, write_json

DENSE = {"request_points": 200, "point_separation": 3.0, "initial_requests": 100, "wave_max": 50, "duration": 60.0}
CASES = (
    ("gridtown", "gridtown", 10, {}),
    ("Town10HD", "Town10HD", 100, {"demand": DENSE, "episode": {"time_cap": 150.0}}),
)


def run(label: str, map_name: str, vehicles: int, extra: dict, record: bool, tmp: Path) -> tuple[Path, float]:
    config = {"map": {"name": map_name}, "fleet": {"vehicles": vehicles}, "render": {"record": record}, **extra}
    cfg = tmp / f"{label}-{record}.yaml"
    cfg.write_text(yaml.safe_dump(config))
    out = tmp / f"{label}-{'rec' if record else 'off'}"
    cmd = [sys.executable, "-m", "lmmcodrive", "compare", "--config", str(cfg), "--methods", "df", "--episodes", "1",
           "--out", str(out), "--no-report", "--jobs", "1"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    cell = next(p for p in (out / "episodes").iterdir() if p.is_dir())
    return out, json.loads((cell / "cell.json").read_text())["wall_s"]  # the episode alone, not the process


def measure_page(page: Path, frames: int) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,900", "--disable-dev-shm-usage"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver") or "chromedriver"), options=options)
    try:
        t = time.perf_counter()
        driver.get(page.as_uri())
        while not driver.execute_script("return LMMV.state().ready"):
            time.sleep(0.05)
        load_s = time.perf_counter() - t
        full = driver.execute_script(f"return LMMV.bench({frames})")
        driver.execute_script("LMMV.seek(30); LMMV.zoomFleet()")
        zoomed = driver.execute_script(f"return LMMV.bench({frames})")
        speed = "const s = document.getElementById('speed'); s.value = '10'; s.dispatchEvent(new Event('change'));"
        driver.execute_script(f"LMMV.seek(0); {speed} LMMV.play(true)")
        start = driver.execute_script("return LMMV.state().drawn")
        time.sleep(3.0)
        played = (driver.execute_script("return LMMV.state().drawn") - start) / 3.0
        driver.execute_script("LMMV.play(false)")
        return {"load_s": load_s, "full": full, "zoomed": zoomed, "playback_fps": played}
    finally:
        driver.quit()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", help="JSON output path (default benchmarks/results/viewer.json)")
    parser.add_argument("--only", help="comma-separated episodes to keep (gridtown, Town10HD)")
    parser.add_argument("--time-cap", type=float, help="episode time cap [simulated s] (default each case's)")
    parser.add_argument("--frames", type=int, default=300, help="frames drawn per measurement (default 300)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for label, map_name, vehicles, extra in CASES:
            if args.only and label not in args.only.split(","):
                continue
            if args.time_cap is not None:
                extra = {**extra, "episode": {"time_cap": args.time_cap}}
            if map_name != "gridtown":
                path = shared_map(map_name)
                if path is None:
                    print(f"{label}: skipped (no {map_name}.xodr in ../shared/maps)")
                    continue
                map_name = str(path)
            _, off_s = run(label, map_name, vehicles, extra, False, tmp)
            out, rec_s = run(label, map_name, vehicles, extra, True, tmp)
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "lmmcodrive", "view", str(out)], check=True, capture_output=True)
            view_s = time.perf_counter() - t
            cell = next(p for p in (out / "episodes").iterdir() if p.is_dir())
            sizes = {
                "cell_js_mb": (cell / "view.js").stat().st_size / 1e6,
                "map_js_mb": sum(p.stat().st_size for p in (out / "viewer").glob("*.js")) / 1e6,
                "page_mb": (out / "viewer.html").stat().st_size / 1e6,
            }
            page = measure_page(out / "viewer.html", args.frames)
            rows.append(
                {
                    "episode": f"{label} {vehicles} CAVs",
                    "wall_off_s": off_s,
                    "wall_record_s": rec_s,
                    "record_ratio": rec_s / off_s,
                    "view_s": view_s,
                    **sizes,
                    "load_s": page["load_s"],
                    "draw_ms_full": page["full"]["mean_ms"],
                    "draw_p90_ms_full": page["full"]["p90_ms"],
                    "draw_ms_zoomed": page["zoomed"]["mean_ms"],
                    "fps_full": page["full"]["fps"],
                    "fps_zoomed": page["zoomed"]["fps"],
                    "playback_fps": page["playback_fps"],
                }
            )
    columns = [("episode", "episode"), ("wall_off_s", "run s, record off"), ("wall_record_s", "run s, recorded"),
               ("record_ratio", "ratio"), ("view_s", "view s"), ("cell_js_mb", "episode MB"), ("map_js_mb", "map MB"),
               ("load_s", "page load s"), ("draw_ms_full", "draw ms (map)"), ("draw_p90_ms_full", "p90 ms"),
               ("draw_ms_zoomed", "draw ms (zoomed)"), ("fps_full", "fps (map)"), ("fps_zoomed", "fps (zoomed)"),
               ("playback_fps", "playback fps")]  # fmt: skip
    table = [[round(r[k], 2) if isinstance(r[k], float) else r[k] for k, _ in columns] for r in rows]
    print_table("The episode viewer", [h for _, h in columns], table)
    write_json("viewer", {"rows": rows}, args.out)


if __name__ == "__main__":
    main()
