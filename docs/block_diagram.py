"""Draws docs/block-diagram.png: one cycle of the loop, SYNC -> decode -> supervise -> estimate -> control -> encode.

Run from the repository root: ``python docs/block_diagram.py`` (matplotlib only).
"""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

BOXES = {
    # name: (x, y, w, h, text, colour)
    "drives": (0.3, 4.3, 2.4, 1.1, "3 CiA 402 drives\n(cyclic synchronous torque)\n+ strain-gauge node", "#f4d6d6"),
    "bus": (3.4, 4.3, 1.6, 1.1, "CAN bus\n(can0, vcan0, local,\nvirtual)", "#eeeeee"),
    "port": (5.7, 4.3, 2.5, 1.1, "hardware port\ncycle/canopen_port.py\n(drivers/: COB-IDs, units)", "#f4d6d6"),
    "super": (8.9, 4.3, 2.4, 1.1, "supervisor\ncycle/supervisor.py\nUpdate | Hold | Stop", "#dde8f4"),
    "kf": (8.9, 2.5, 2.4, 1.1, "Kalman filter\ncontrol/estimator.py\njoint 1 + modal states", "#dde8f4"),
    "ctl": (5.7, 2.5, 2.5, 1.1, "controllers/\nrigid: joints 2-3\ndamping: joint 1", "#e3f1dd"),
    "traj": (5.7, 0.7, 2.5, 1.1, "trajectory\ncontrollers/trajectory.py\nq, qd, qdd, jerk", "#e3f1dd"),
    "log": (8.9, 0.7, 2.4, 1.1, "run records, a row a cycle\n(written between cycles)\ncycles.csv, can.log, run.json",
            "#fff2cc"),
}
ARROWS = [
    ("port", "bus", "SYNC (1)"), ("bus", "drives", "SYNC, RPDOs"), ("drives", "bus", "TPDOs (2)"),
    ("bus", "port", "TPDOs"),
    ("port", "super", "decoded, SI (3)"), ("super", "kf", "usable (4)"), ("kf", "ctl", "estimate (5)"),
    ("traj", "ctl", "reference"), ("ctl", "port", "torques -> RPDOs (6)"),
]


def _centre(b):
    x, y, w, h = BOXES[b][:4]
    return x + w / 2, y + h / 2


def _edge(b, towards, dy=0.0):
    """Where the line from box ``b``'s centre (raised by ``dy``) towards the point ``towards`` leaves the box."""
    x, y, w, h = BOXES[b][:4]
    cx, cy = x + w / 2, y + h / 2 + dy
    tx, ty = towards
    dx, dyy = tx - cx, ty - cy
    sx = (w / 2 + 0.08) / abs(dx) if dx else float("inf")
    sy = (h / 2 + 0.08) / abs(dyy) if dyy else float("inf")
    s = min(sx, sy)
    return cx + dx * s, cy + dyy * s


def main(path: Path | None = None) -> Path:
    path = path or Path(__file__).with_name("block-diagram.png")
    fig, ax = plt.subplots(figsize=(11.5, 5.8))
    for x, y, w, h, text, colour in BOXES.values():
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.05", fc=colour, ec="0.3"))
        ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=8.5)
    offsets = {("bus", "drives"): 0.25, ("drives", "bus"): -0.25, ("port", "bus"): 0.25, ("bus", "port"): -0.25}
    for a, b, label in ARROWS:
        dy = offsets.get((a, b), 0.0)
        ca, cb = _centre(a), _centre(b)
        p1 = _edge(a, (cb[0], cb[1] + dy), dy)
        p2 = _edge(b, (ca[0], ca[1] + dy), dy)
        ax.add_patch(FancyArrowPatch(p1, p2, arrowstyle="-|>", mutation_scale=14, color="0.2"))
        if label:
            horizontal = abs(p2[0] - p1[0]) > abs(p2[1] - p1[1])
            lx, ly = (p1[0] + p2[0]) / 2, (p1[1] + p2[1]) / 2
            ax.text(lx + (0 if horizontal else 0.08), ly + (0.1 if horizontal else 0), label,
                    ha="center" if horizontal else "left", va="bottom" if horizontal else "center", fontsize=7.5,
                    color="0.15")
    ax.text(0.3, 6.0, "One cycle of fivebar-hil: the master sends SYNC (1); drives and gauge answer with TPDOs (2); "
            "the drivers decode them to SI (3);\nthe supervisor judges them (4); the filter estimates, the controllers "
            "compute (5); RPDOs carry the torques, acting at the next SYNC (6).", fontsize=8.5)
    ax.text(0.3, 0.9, "fivebar_hil/cycle/loop.py runs this once a period,\nthe same on the CAN bus, bus-less "
            "(cycle/sim_port.py)\nand from a recorded can.log (cycle/replay_port.py).\nSafe stop on every exit: "
            "quick stop with zero\ntorque, then disable voltage.", fontsize=8, va="bottom")
    ax.set_xlim(0, 11.6)
    ax.set_ylim(0.4, 6.6)
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    print(main())
