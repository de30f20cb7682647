"""The shipped config TOMLs carry each key's description from its dataclass field, and nothing else."""
import dataclasses
import tomllib

import pytest

from tests.conftest import REPO
from tse_fb import config_template
from tse_fb.config import field
from tse_fb.sysconfig import TABLES

SHIPPED = [REPO / "configs" / "sim.toml", REPO / "configs" / "lab.toml"]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_comments_are_the_field_docs(path):
    text = path.read_text()
    new, problems = config_template.render(text)
    assert problems == []                       # every table has a dataclass, every key a documented field
    assert new == text, "run: python -m tse_fb.config_template --write configs/sim.toml configs/lab.toml"


def test_sim_config_gives_every_required_field():
    assert config_template.missing_required((REPO / "configs" / "sim.toml").read_text()) == []


def test_a_key_without_a_field_and_an_unknown_table_are_named():
    text = (REPO / "configs" / "sim.toml").read_text().replace("[drives]\n", "[drives]\nwatchdog = 0.1\n", 1)
    text += "\n[drives.extra]\nx = 1\n[nowhere]\ny = 2\n"
    _, problems = config_template.render(text)
    assert "drives.watchdog: no such field in [drives]" in problems
    assert "[drives.extra]: no dataclass reads this table" in problems and "nowhere.y: no such field in [nowhere]" in problems


def test_write_replaces_the_block_above_a_key_and_keeps_the_rest(tmp_path):
    sim = (REPO / "configs" / "sim.toml").read_text()
    doc = "# quick stop of all six when no command was obeyed for this long (s); armed by the first command\n"
    assert doc in sim
    stale = sim.replace(doc, "# an old wording\n# on two lines\n", 1).replace(
        "[drives]\n", "[drives]\n# free note above the table's keys\n\n", 1)
    path = tmp_path / "c.toml"
    path.write_text(stale)
    assert config_template.main(["--check", str(path)]) == 1
    assert path.read_text() == stale                                   # --check writes nothing
    assert config_template.main(["--write", str(path)]) == 0
    text = path.read_text()
    assert doc in text and "an old wording" not in text and "# free note above the table's keys\n\n" in text
    assert tomllib.loads(text) == tomllib.loads(sim)                   # values untouched
    assert text.startswith("# tse-fb system config")                   # file header kept
    assert config_template.main(["--check", str(path)]) == 0


@dataclasses.dataclass(frozen=True)
class _Ekf:
    q: float = field(1.0, doc="process noise of the EKF")


@dataclasses.dataclass(frozen=True)
class _Ukf:
    alpha: float = field(1e-3, doc="sigma-point spread of the UKF")


@dataclasses.dataclass(frozen=True)
class _Plant:
    mass_kg: float = field(doc="moving mass (kg)")
    filter: dict = field(default_factory=dict, doc="chosen by kind")


def _by_kind(path, table):
    return {"ekf": _Ekf, "ukf": _Ukf}.get(table.get("kind"))


def test_a_table_chosen_by_kind_through_a_hook_and_a_missing_required_field():
    tables = {"": TABLES[""], "plant": _Plant, "plant.filter": _by_kind}
    text = '[plant]\n[plant.filter]\n# old\nalpha = 0.01\n'
    new, problems = config_template.render(text.replace("[plant.filter]\n", '[plant.filter]\nkind = "ukf"\n'), tables)
    assert "# sigma-point spread of the UKF\nalpha = 0.01" in new and "# old" not in new
    assert problems == ["plant.filter.kind: no such field in [plant.filter]"]  # _Ukf has no kind field
    assert config_template.missing_required(text, tables) == ["plant.mass_kg"]
    _, problems = config_template.render('[plant]\nmass_kg = 1.0\n[plant.filter]\nkind = "pf"\n', tables)
    assert "[plant.filter]: no dataclass reads this table" in problems
