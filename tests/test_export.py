"""Firmware export (issue 9): JSON round trip, the C header against the JSON, hashes, CLI and bad input."""
from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest

from controllers import export as E
from controllers.design import DesignSettings, design_balance
from controllers.estimators import TiltFilter, design_estimator, export_coefficients
from controllers.supervisor import HandoverRule, SupervisorSettings
from verification.cli import main
from verification.system import controller_design_from_balance
from verification.system import controller_design


@pytest.fixture(scope="module")
def design():
    return controller_design("reference")


@pytest.fixture(scope="module")
def estimator(design):
    return design_estimator(design.vehicle)


@pytest.fixture(scope="module")
def artefact(design, estimator):
    return E.export_controller(design, estimator, SupervisorSettings())


@pytest.fixture(scope="module")
def small_design():
    """A cheap second design (3 x 2 schedule) for hash tests."""
    st = DesignSettings(yaw_rate_nodes=(-2.0, 0.0, 2.0), flywheel_speed_factors=(0.9, 1.1))
    return controller_design_from_balance("reference", design_balance("reference", st))


# --- JSON ----------------------------------------------------------------------------------------

def test_json_round_trip_gives_identical_numbers(design, estimator, artefact, tmp_path):
    path = tmp_path / "a.json"
    path.write_text(E.json_text(artefact))
    back = E.load_export(path)
    assert back == artefact
    sch, hs, law = design.balance.schedule, design.handover, design.tiltup
    for name, ref in (("K", sch.K), ("x_eq", sch.x_eq), ("u_eq", sch.u_eq), ("yaw_rate", sch.yaw_rate),
                      ("flywheel_speed", sch.flywheel_speed)):
        np.testing.assert_array_equal(E.parameter(back, "schedule", name), ref)     # bit for bit
    for name, ref in (("S", hs.S), ("rho", hs.rho), ("yaw_rate", hs.yaw_rate)):
        np.testing.assert_array_equal(E.parameter(back, "handover", name), ref)
    for f in fields(law):
        np.testing.assert_array_equal(E.parameter(back, "law", f.name), getattr(law, f.name))
    st = SupervisorSettings()
    for f in fields(st):
        if f.name != "handover_rule":
            assert E.parameter(back, "supervisor", f.name) == getattr(st, f.name)
    kf = estimator.tilt
    for name in ("F", "Q", "P0", "K_ss", "P_ss"):
        np.testing.assert_array_equal(E.parameter(back, "kalman", name), getattr(kf, name))
    assert E.parameter(back, "control", "dt") == design.vehicle.control_period
    # a second export of the same design is the same text
    assert E.json_text(E.export_controller(design, estimator, SupervisorSettings())) == path.read_text()


_SCALAR_ALIAS = {"dt": ("control", "dt"), "alpha_lpf": ("front_end", "alpha_coeff"),
                 "fwd_accel_lpf": ("front_end", "accel_coeff"), "still_mean_lpf": ("front_end", "still_mean_coeff"),
                 "wheel_alpha": ("wheels", "alpha"), "wheel_beta": ("wheels", "beta"),
                 "kf_sigma_u0": ("kalman", "unmodelled_accel"), "kf_kappa": ("kalman", "unmodelled_accel_per_rate")}


def _locate(name):
    """(section, parameter, index) of one of controllers/estimators.export_coefficients' names."""
    if name in _SCALAR_ALIAS:
        return (*_SCALAR_ALIAS[name], None)
    if m := re.fullmatch(r"lever_arm_([xyz])", name):
        return "front_end", "lever_arm", ("xyz".index(m.group(1)),)
    if m := re.fullmatch(r"kf_(F|Q|P0|Pss)(\d)(\d)", name):
        return "kalman", {"Pss": "P_ss"}.get(m.group(1), m.group(1)), (int(m.group(2)), int(m.group(3)))
    if m := re.fullmatch(r"kf_Kss_(still_)?(gyro|accel)(\d)", name):
        return "kalman", "K_ss_still" if m.group(1) else "K_ss", (int(m.group(3)), 0 if m.group(2) == "gyro" else 1)
    if name.startswith("kf_"):
        return "kalman", name[3:], None
    if name.startswith("cf_"):
        return "complementary", name[3:], None
    for sec in ("front_end", "wheels"):
        if name in _FIELDS[sec]:
            return sec, name, None
    raise KeyError(name)


_FIELDS = {"front_end": {"gravity", "compensate", "encoder_accel", "reject", "reject_threshold", "still_rate",
                         "still_accel", "still_rate_dev", "still_accel_dev", "still_steps", "still_mean_cap"},
           "wheels": {"wheel_radius", "half_track", "count_to_rad", "k_yaw"}}


@pytest.mark.parametrize("tilt", list(TiltFilter))
def test_every_estimator_coefficient_is_exported_with_its_unit(design, tilt):
    """Method vs method: each constant of controllers/estimators.export_coefficients is in the artefact,
    with the same value and the same unit."""
    est = design_estimator(design.vehicle, tilt=tilt)
    p = E.export_controller(design, est, SupervisorSettings())["parameters"]
    coeff = export_coefficients(est)
    assert len(coeff) > 20
    for name, (value, unit) in coeff.items():
        sec, par, idx = _locate(name)
        leaf = p[sec][par]
        got = leaf["value"] if idx is None else np.asarray(leaf["value"])[idx]
        if value is None or (isinstance(value, float) and not np.isfinite(value)):
            assert got is None, name
            continue
        assert got == value, name
        if idx is None or len(idx) == 1:
            assert leaf["unit"] == unit, (name, leaf["unit"], unit)
        else:
            assert leaf["element_units"][idx[0]][idx[1]] == unit, name


def test_inputs_hash_changes_with_the_design_and_only_then(design, small_design, estimator):
    base = E.export_controller(design, estimator, SupervisorSettings())
    again = E.export_controller(design, estimator, SupervisorSettings())
    assert base["inputs_hash"] == again["inputs_hash"] and base["content_hash"] == again["content_hash"]
    changed = {
        "schedule grid": E.export_controller(small_design, estimator, SupervisorSettings()),
        "supervisor dwell": E.export_controller(design, estimator, SupervisorSettings(dwell_s=0.6)),
        "handover rule": E.export_controller(design, estimator, SupervisorSettings(handover_rule=HandoverRule.ANGLE)),
        "tilt filter": E.export_controller(design, design_estimator(design.vehicle, tilt=TiltFilter.COMPLEMENTARY),
                                           SupervisorSettings()),
        "tilt-up law": E.export_controller(dataclasses.replace(design, tiltup=dataclasses.replace(
            design.tiltup, yaw_slew=design.tiltup.yaw_slew * 1.01)), estimator, SupervisorSettings()),
    }
    hashes = {base["inputs_hash"]} | {a["inputs_hash"] for a in changed.values()}
    assert len(hashes) == 1 + len(changed)
    assert all(re.fullmatch(r"sha256:[0-9a-f]{64}", h) for h in hashes)
    # the balance design's own hash (vehicle + design settings) enters: the small design's differs too
    assert small_design.balance.inputs_hash != design.balance.inputs_hash


def test_loader_rejects_damaged_artefacts(artefact, tmp_path):
    def bad(mutate, match):
        a = json.loads(json.dumps(artefact))
        mutate(a)
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(a))
        with pytest.raises(E.ExportError, match=match):
            E.load_export(p)

    def edit_gain(a):
        a["parameters"]["schedule"]["K"]["value"][0][0][0][1] += 1e-12
    bad(edit_gain, "content_hash")
    bad(lambda a: a.update(format_version=99), "format_version = 99")
    bad(lambda a: a.update(format="other"), "format")
    bad(lambda a: a["parameters"]["handover"]["rho"].update(shape=[2]), r"parameters.handover.rho: shape")
    bad(lambda a: a["parameters"].pop("law"), r"parameters.law: missing")
    bad(lambda a: a["parameters"]["law"]["kd"].update(value="6"), r"parameters.law.kd = '6'")
    p = tmp_path / "trunc.json"
    p.write_text(E.json_text(artefact)[:500])
    with pytest.raises(E.ExportError, match="not valid JSON"):
        E.load_export(p)


def test_unknown_python_parameter_is_not_dropped(design, estimator):
    """A parameter the C step does not know (new on the Python side) stops the export."""
    @dataclasses.dataclass(frozen=True)
    class Extended(SupervisorSettings):
        new_threshold: float = 1.0
    with pytest.raises(E.ExportError, match="new_threshold not known"):
        E.export_controller(design, estimator, Extended())


def test_delay_augmented_schedule_is_refused(design, estimator):
    st = DesignSettings(yaw_rate_nodes=(0.0,), flywheel_speed_factors=(1.0,), delay_samples=1)
    bal = design_balance("reference", st)
    with pytest.raises(E.ExportError, match="delay_samples = 1"):
        E.export_controller(dataclasses.replace(design, balance=bal), estimator, SupervisorSettings())


def test_steps_to_reach_reproduces_the_accumulated_timer():
    for tau, dt in ((0.5, 0.002), (0.15, 0.002), (8.0, 0.002), (0.2, 1 / 300), (0.1, 0.1), (1e-9, 0.002)):
        n = E.steps_to_reach(tau, dt)
        acc = [0.0]
        for _ in range(n):
            acc.append(acc[-1] + dt)
        assert acc[n] >= tau and (n == 0 or acc[n - 1] < tau)
        assert abs(n - tau / dt) <= 1 + 1e-9          # and it is the obvious count up to rounding
    assert E.steps_to_reach(0.0, 0.002) == 0


# --- C header ------------------------------------------------------------------------------------

def _parse_header(text):
    scalars = dict(re.findall(r"^#define (TILTUP_\w+) TILTUP_R\(([^)]*)\)", text, re.M))
    ints = dict(re.findall(r"^#define (TILTUP_\w+) (-?\d+)\b", text, re.M))
    arrays = {m.group(1): [float(x) for x in re.findall(r"TILTUP_R\(([^)]*)\)", m.group(3))]
              for m in re.finditer(r"static const tiltup_real (TILTUP_\w+)\[(\d+)\] = \{(.*?)\};", text, re.S)}
    return scalars, ints, arrays


@pytest.mark.parametrize("precision", E.PRECISIONS)
def test_header_holds_the_same_numbers_as_the_json(artefact, precision):
    text = E.c_header(artefact, precision)
    scalars, ints, arrays = _parse_header(text)
    n = 0
    for sec, table in artefact["parameters"].items():
        for name, leaf in table.items():
            ident = E.sanitize_identifier(sec, name)
            v = leaf["value"]
            if v is None:
                assert f"{ident}: not available" in text
            elif "shape" in leaf:
                assert arrays[ident] == np.asarray(v, float).ravel().tolist(), ident     # exact
                assert ints[f"{ident}_LEN"] == str(int(np.prod(leaf["shape"])))
            elif leaf["unit"] in ("bool", "steps", "code", "counts"):
                assert int(ints[ident]) == v
            else:
                assert float(scalars[ident]) == v, ident
            n += 1
    assert n > 100
    assert f"inputs_hash: {artefact['inputs_hash']}" in text                         # comment
    assert f'#define TILTUP_INPUTS_HASH "{artefact["inputs_hash"]}"' in text        # constant
    assert f"#define TILTUP_USE_FLOAT {1 if precision == 'float' else 0}" in text
    assert ints["TILTUP_MODE_BALANCE"] == "3" and ints["TILTUP_NX"] == "6"


def test_sanitize_identifier():
    assert E.sanitize_identifier("law", "k_yaw_i") == "TILTUP_LAW_K_YAW_I"
    assert E.sanitize_identifier("front end", "lever-arm (m)") == "TILTUP_FRONT_END_LEVER_ARM_M"
    assert E.sanitize_identifier("a", "ω_f") == "TILTUP_A_F"
    assert re.fullmatch(r"[A-Z_][A-Z0-9_]*", E.sanitize_identifier("9x", "$$y"))


def test_identifier_collisions_are_refused(artefact):
    a = json.loads(json.dumps(artefact))
    a["parameters"]["law"]["k-yaw"] = dict(a["parameters"]["law"]["k_yaw"])
    a["content_hash"] = E.content_hash(a["parameters"])
    with pytest.raises(E.ExportError, match="both become TILTUP_LAW_K_YAW"):
        E.c_header(a)


def test_vehicle_name_is_escaped_in_c(artefact):
    a = dict(artefact, vehicle='evil"*/ name\\')
    text = E.c_header(a)
    line = next(ln for ln in text.splitlines() if ln.startswith("#define TILTUP_VEHICLE_NAME"))
    assert '"evil\\042*/ name\\134"' in line


# --- CLI -----------------------------------------------------------------------------------------

def test_cli_exports_json_and_c_atomically(design, tmp_path, capsys):
    assert main(["export", "reference", "--out", str(tmp_path / "j")]) == 0
    out = capsys.readouterr().out
    assert "control period" in out and " s" in out and "rad/s" in out and "N m" in out
    a = E.load_export(tmp_path / "j" / E.JSON_NAME)
    assert a["vehicle"] == "reference"
    assert main(["export", "reference", "--format", "c", "--precision", "float", "--out", str(tmp_path / "c")]) == 0
    names = sorted(p.name for p in (tmp_path / "c").iterdir())
    assert names == sorted([E.PARAMS_HEADER, *E.C_SOURCES])                      # no temp files left
    assert a["inputs_hash"] in (tmp_path / "c" / E.PARAMS_HEADER).read_text()


def test_cli_design_file_gives_the_same_export_as_the_vehicle(design, tmp_path, capsys):
    f = tmp_path / "design.json"
    f.write_text(json.dumps(design.balance.to_dict() | {"report": {"anything": 1}}))
    assert main(["export", str(f), "--out", str(tmp_path / "a")]) == 0
    assert main(["export", "reference", "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / E.JSON_NAME).read_text() == (tmp_path / "b" / E.JSON_NAME).read_text()
    # the design was made for reference: exporting it for another vehicle is refused
    assert main(["export", str(f), "--vehicle", "paper-prototype", "--out", str(tmp_path / "c")]) == 2
    assert "was not made for vehicle 'paper-prototype'" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("content, match", [
    ('{"format": "tiltup-balance-design-1", "lqr": ', "not valid JSON"),
    ('[1, 2]', "expected a JSON object"),
    ('{"format": "something-else"}', "format = 'something-else'"),
    ('{"format": "tiltup-balance-design-1"}', "missing key"),
    (b"\xff\xfe{}", "not UTF-8"),
])
def test_malformed_design_file_is_one_line_exit_2(tmp_path, capsys, content, match):
    f = tmp_path / "design.json"
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    assert main(["export", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err and str(f) in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_malformed_design_file_subprocess(tmp_path):
    f = tmp_path / "broken.json"
    f.write_text('{"format": "tiltup-balance-design-1", "lqr": {"K": [[1]]}}')
    r = subprocess.run([sys.executable, "-m", "verification.cli", "export", str(f), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.startswith("tiltup export: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert "broken.json" in r.stderr and r.stdout == ""
    assert not (tmp_path / "o").exists()


def test_cli_output_path_that_is_a_file(design, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["export", "reference", "--out", str(f)]) == 2
    assert "cannot create the output directory" in capsys.readouterr().err
    assert f.read_text() == "x"


def test_write_files_leaves_no_partial_or_temp_files(tmp_path, monkeypatch):
    calls = []
    real = E.os.replace

    def failing(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(src, dst)
    monkeypatch.setattr(E.os, "replace", failing)
    with pytest.raises(E.ExportError, match="No space left"):
        E.write_files(tmp_path, {"a.txt": "1", "b.txt": "2"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]      # temp files removed
