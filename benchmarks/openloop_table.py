#!/usr/bin/env python3
"""One compact Markdown table from one or more ``ltr2 bench openloop`` results.json files.

    scripts/env.sh python3 benchmarks/openloop_table.py runs/bench/openloop_*/results.json
"""

from __future__ import annotations

import json


def table(path: str) -> str:
    r = json.load(open(path))
    levels = [f"{x:g}" for x in r["config"]["openloop"]["yaw_noise_deg"]]
    head = (f"**{r['scenario']}** (seed {r['seed']}, {r['length_m']:.0f} m, {r['pairs']} pairs, "
            f"stride {r['config']['openloop']['stride']}, git {r['git_revision']})\n\n")
    cols = " | ".join(f"RTE / RYE / success @ {lv}°" for lv in levels)
    lines = [f"| method | {cols} | ms median / p95 @ 0° |", "|---|" + "---|" * (len(levels) + 1)]
    for m in r["methods"]:
        cells = []
        for lv in levels:
            x = r["results"][m][lv]
            cells.append(f"{x['rte_m']:.3f} m / {x['rye_deg']:.2f}° / {x['success_rate']:.0%}")
        x0 = r["results"][m][levels[0]]
        ms = f"{x0['ms_per_frame_median']:.1f} / {x0['ms_per_frame_p95']:.1f}"
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {ms} |")
    d = r["doppler"]
    lines.append(f"\nDoppler ego-speed error: median {d['speed_error_median_mps']:.3f} m/s, "
                 f"p95 {d['speed_error_p95_mps']:.3f} m/s ({d['frames']} frames).\n")
    return head + "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from ltr2_core.validate import OneLineParser, existing_file

    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=existing_file, nargs="+", help="results.json files of ltr2 bench openloop")
    args = ap.parse_args(argv)
    print("\n\n".join(table(str(p)) for p in args.results))


if __name__ == "__main__":
    main()
