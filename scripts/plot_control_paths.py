"""The desired marker path and the camera's, seen from above, for closed-loop logs of ``spa control``.

    python scripts/plot_control_paths.py A.mcap [B.mcap ...] -o paths.png

One panel per log (titled with its feedback and the control section's path deviation), x-y in mm.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers import experiment  # noqa: E402
from spa import io  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", metavar="LOG")
    ap.add_argument("-o", "--output", required=True, metavar="PNG")
    args = ap.parse_args()
    fig, axes = plt.subplots(1, len(args.logs), figsize=(5 * len(args.logs), 5), squeeze=False)
    for ax, path in zip(axes[0], args.logs, strict=True):
        log = io.read_log(path)
        if experiment.REFERENCE_TOPIC not in log.channels:
            print(f"plot_control_paths: error: {path} has no {experiment.REFERENCE_TOPIC} (not a spa control log)",
                  file=sys.stderr)
            return 2
        feedback = log.metadata.get("spa", {}).get("feedback", "?")
        section = experiment.control_section(log.channels, feedback)
        ref, cam = log.channels[experiment.REFERENCE_TOPIC], log.channels["/camera/marker"]
        ax.plot(1e3 * np.asarray(ref.fields["marker_position_m.x"]),
                1e3 * np.asarray(ref.fields["marker_position_m.y"]),
                color="k", lw=1.5, label="desired")
        ax.plot(1e3 * cam.fields["position_m.x"], 1e3 * cam.fields["position_m.y"], ".", ms=2, color="tab:blue",
                label="camera")
        dev = section["path_deviation_mm"]
        note = "" if dev is None else f": mean {dev['mean']:.2f} mm, max {dev['max']:.2f} mm"
        ax.set_title(f"{feedback} feedback{note}", fontsize=10)
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.output, dpi=110)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
