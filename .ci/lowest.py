"""Print a pip requirement pinning every dependency of pyproject.toml at its lower bound, except
torch and torchvision (CI keeps the build these machines serve): the lowest-bounds check."""

import re
import tomllib
from pathlib import Path

KEEP = {"torch", "torchvision"}
project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
for requirement in project["project"]["dependencies"]:
    name, bound = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9.]+)", requirement).groups()
    if name not in KEEP:
        print(f"{name}=={bound}.*")  # the lowest minor release the bound allows
