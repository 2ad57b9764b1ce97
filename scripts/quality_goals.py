"""The motion-quality goals (README "Motion quality"), checked on `engine-cli quality --json`
reports of the held-out set: one at 1500 steps, one at the run's last step. Prints each goal with
its figure and exits 1 when any is missed.

    python3 scripts/quality_goals.py --at-1500 A.json --final B.json
"""
import argparse
import json
import sys


def figures(path):
    r = json.load(open(path))
    g, d = r["overall"]["generated"], r["overall"]["data"]
    gaps = {c["class"]: c["generated"]["start_distance"] - c["data"]["start_distance"] for c in r["classes"]}
    return {
        "accel": g["joint_accel"] / d["joint_accel"],
        "speed": g["joint_speed"] / d["joint_speed"],
        "fit": g["fit_residual"],
        "gaps": gaps,
        "facing": r["placement"]["mean_facing_gap"],
        "interpen": g["interpenetration"] / max(d["interpenetration"], 1e-12),
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--at-1500", required=True, help="quality --json of the step-1500 checkpoint")
    p.add_argument("--final", required=True, help="quality --json of the last checkpoint")
    a = p.parse_args()
    early, last = figures(a.at_1500), figures(a.final)
    worst = max(last["gaps"], key=lambda c: abs(last["gaps"][c]))
    outside = [c for c, x in last["gaps"].items() if abs(x) > 0.2]
    goals = [
        ("acceleration at 1500 steps <= 6x the data's", f"{early['accel']:.2f}x", early["accel"] <= 6),
        ("speed at 1500 steps within 0.7-1.3x", f"{early['speed']:.2f}x", 0.7 <= early["speed"] <= 1.3),
        ("acceleration <= 2x the data's", f"{last['accel']:.2f}x", last["accel"] <= 2),
        ("speed within 0.7-1.3x", f"{last['speed']:.2f}x", 0.7 <= last["speed"] <= 1.3),
        ("rigid fit residual <= 3 cm", f"{100 * last['fit']:.1f} cm", last["fit"] <= 0.03),
        (
            "every class's frame-0 distance within 0.2 m",
            f"{len(last['gaps']) - len(outside)} of {len(last['gaps'])}, worst {worst} {last['gaps'][worst]:+.3f} m",
            not outside,
        ),
        ("facing within 20 deg on average", f"{last['facing']:.1f} deg", last["facing"] <= 20),
        ("interpenetration <= 2x the data's", f"{last['interpen']:.2f}x", last["interpen"] <= 2),
    ]
    for name, value, ok in goals:
        print(f"{'met   ' if ok else 'MISSED'} {name}: {value}")
    missed = sum(not ok for _, _, ok in goals)
    print(f"quality goals: {len(goals) - missed} of {len(goals)} met")
    sys.exit(1 if missed else 0)


if __name__ == "__main__":
    main()
