"""docs/your_fruit.md's worked example (the apple), executed command by command as the guide shows it."""

import json
import re
from pathlib import Path

from entry import call

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "your_fruit.md"


def guide_commands():
    blocks = re.findall(r"```bash\n(.*?)```", GUIDE.read_text(), flags=re.S)
    return [line.strip() for b in blocks for line in b.splitlines() if line.strip()]


def test_the_apple_goes_from_the_guide_to_a_validated_robust_table_and_the_emulated_hand(tmp_path):
    from jaxgrasp_hand.cli import main as hand_main
    from jaxgrasp_hand.emulator import EmulatedHand

    from jaxgrasp.cli import main as jaxgrasp_main

    cmds = guide_commands()
    assert [c.split()[:2] for c in cmds] == [["jaxgrasp", "sweep"], ["jaxgrasp", "validate"], ["jaxgrasp", "export"],
                                             ["jaxgrasp-hand", "grasp"], ["jaxgrasp-hand", "emulate"],
                                             ["jaxgrasp-hand", "pick"], ["jaxgrasp", "sweep"], ["jaxgrasp", "validate"],
                                             ["jaxgrasp", "export"], ["jaxgrasp-hand", "pick"]]
    runs = tmp_path / "runs"
    with EmulatedHand(contact_angle=[600] * 6) as hand:
        outputs = []
        for c in cmds:
            if c.startswith("jaxgrasp-hand emulate"):
                continue  # served in-process above: the same emulator, on its own pty
            args = c.replace("runs/", f"{runs}/").replace("/dev/pts/5", hand.port).split()
            # each command's entry point, called in this process (as `jaxgrasp` / `jaxgrasp-hand` call it), from
            # the repository's root as the guide runs it
            r = call(hand_main if args[0] == "jaxgrasp-hand" else jaxgrasp_main, args[1:], cwd=ROOT)
            assert r.returncode == 0, (c, r.stderr)
            outputs.append(r.stdout)
    table = [line.split(",") for line in (runs / "apple" / "forces.csv").read_text().splitlines()]
    head = table[0]
    rows = [dict(zip(head, r)) for r in table[1:]]
    assert len(rows) == 12 and all(r["status"] == "feasible" for r in rows)
    assert all(float(r["robust_cost"]) > 1 for r in rows)
    v = json.loads((runs / "apple" / "validation.json").read_text())
    assert v["held"] == v["simulated"] == 12
    t = json.loads((runs / "apple_table.json").read_text())
    assert t["channels"] == ["thumb_bend", "index", "middle"] and t["limits"]["grasp_limit"] == 10.0
    assert "write FORCE_SET" in outputs[3] and "would send" in outputs[3]
    # the whole pick on the emulator: every stage in the table's order, each measured within the limit
    stages = re.findall(r"stage (\w+): measured forces \(N\): (.*)", outputs[4])
    assert [name for name, _ in stages] == ["hold", "twist_and_pull", "carry"]
    assert all(0 < float(x.split()[1]) <= 10.0 for _, m in stages for x in m.split(", "))
    assert t["keys"] == ["radius"] and all(r["robust"] and r["validation"] == "held" for r in t["rows"])
    # the ellipsoid apple: its table keyed by the radius of equal volume, picked from the caliper's half-widths
    e = json.loads((runs / "apple_ellipsoid_table.json").read_text())
    assert e["shape"] == "ellipsoid" and e["keys"] == ["radius"]
    assert all(r["status"] == "feasible" and r["validation"] == "held" for r in e["rows"])
    stages = re.findall(r"stage (\w+): measured forces \(N\): (.*)", outputs[8])
    assert [name for name, _ in stages] == ["hold", "twist_and_pull", "carry"]
    assert all(0 < float(x.split()[1]) <= 10.0 for _, m in stages for x in m.split(", "))
