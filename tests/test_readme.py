"""The README's API tour runs as written (with the robot path resolved from example-robot-data)."""
import os
import re

from oracles import ROBOTS, erd_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_api_tour_runs():
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    tour = text.split("## API tour", 1)[1]
    code = re.search(r"```python\n(.*?)```", tour, re.S).group(1)
    code = code.replace('"talos_reduced.urdf"', repr(erd_path(ROBOTS["talos"][0])))
    ns = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - our own documentation
    assert ns["tau"].shape == (512, ns["model"].nv)
    assert ns["q"].grad is not None and ns["q"].grad.isfinite().all()
    assert ns["Jee"].shape == (512, 6, ns["model"].nv)
