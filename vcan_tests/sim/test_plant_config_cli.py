"""`fivebar-hil run --plant-config FILE`: the embedded plant gets its own robot description, the controller keeps
--config; with --realtime the plant process is started on it (at the controller's bus settings).  And its two
refusals, each one line before anything is created: a bus that is not the embedded plant's, and a plant of
another kind of robot than the controller's."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import fivebar_hil
from fivebar_hil.cli import main
from fivebar_hil.plant.process import PlantProcess

BUILTIN = Path(fivebar_hil.__file__).parent / "configs" / "fivebar.toml"


@pytest.fixture
def plant_toml(tmp_path) -> Path:
    """The default robot with a strip 10 % stiffer, and bus settings of its own (which the run does not take)."""
    text = BUILTIN.read_text()
    for old, new in (("name = \"fivebar-default\"", "name = \"fivebar-stiffer\""),
                     ("youngs_modulus = 70e9", "youngs_modulus = 77e9"),
                     ("rate_hz = 500.0", "rate_hz = 250.0")):
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "stiffer.toml"
    path.write_text(text)
    return path


def test_plant_config_with_realtime_starts_the_plant_process_on_it(plant_toml, capsys, tmp_path, monkeypatch):
    records: list[dict] = []
    argv = PlantProcess.argv

    def spy(self):
        args = argv(self)
        records.append(json.loads(Path(args[args.index("--config-record") + 1]).read_text()))
        return args

    monkeypatch.setattr(PlantProcess, "argv", spy)
    d = tmp_path / "r"
    rc = main(["run", "--realtime", "--plant-config", str(plant_toml), "--trajectory", "hold", "--duration", "0.5",
               "--max-missing-cycles", "1000", "--plant-late-rpdo-limit", "0", "--json", "--no-plots",
               "--no-extra-files", "--log-dir", str(d)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stopped_by"] == "completed" and s["rate_hz"] == 500.0 and s["cycles"] == 250
    assert s["config"] == "fivebar-default"                            # the controller's
    assert len(records) == 1                                           # one plant process, on the plant's description
    plant = records[0]
    assert plant["name"] == "fivebar-stiffer" and plant["beam"]["youngs_modulus"] == 77e9
    assert plant["bus"]["rate_hz"] == 500.0                            # at the controller's bus settings
    run = json.loads((d / "run.json").read_text())
    assert run["plant_config"]["beam"]["youngs_modulus"] == 77e9 and run["plant_config"]["bus"]["rate_hz"] == 500.0
    assert (d / "plant.log").is_file()


def _refused(capsys, argv: list[str]) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, (rc, err)
    return err[0]


def test_plant_config_on_a_bus_is_refused(plant_toml, capsys, tmp_path):
    d = tmp_path / "r"
    line = _refused(capsys, ["run", "-i", "virtual", "-c", "plant-config-test", "--plant-config", str(plant_toml),
                             "--duration", "0.2", "--no-plots", "--log-dir", str(d)])
    assert line == ("fivebar-hil run: error: --plant-config works on the embedded plant only "
                    "(give --config to `fivebar-hil plant`)")
    assert not d.exists()


def test_plant_config_of_another_kind_of_robot_is_refused(capsys, tmp_path):
    d = tmp_path / "r"
    line = _refused(capsys, ["run", "--plant-config", "single_link", "--duration", "0.2", "--no-plots",
                             "--log-dir", str(d)])
    assert line.startswith("fivebar-hil run: error: --plant-config <builtin single_link>: a single_link robot; ")
    assert line.endswith("the controller's config <builtin fivebar> is a fivebar")
    assert not d.exists()
