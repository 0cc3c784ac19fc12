"""Log readers and writers (pneudiag.io): formats, units, mapping, every bad-input message."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.io

from pneudiag.errors import LogError, UsageError
from pneudiag.io import ChannelMap, ReadOptions, parse_map, read_log, write_log
from pneudiag.logdata import DEFAULT_ACTUATOR, ActuatorLog, Gap, Log

ATM = 101_325.0
PSI = 6894.757293168
ZILLEN = ReadOptions(
    delimiter=";", header=False, thousands=".", channel_map=parse_map(["time=col0:ms", "pressure_p=col2:barg"])
)
FESTO_MAP = parse_map(["time=t:s", "position=desl:mm", "pressure_p=press:bar"])


@pytest.fixture(scope="session")
def realdata() -> Path:
    repo = Path(__file__).resolve().parents[1]
    for candidate in (repo.parent / "shared" / "realdata", Path("/work/shared/realdata")):
        if candidate.is_dir():
            return candidate
    pytest.skip("real measurements (shared/realdata) not available")


def write(tmp_path: Path, text: str, name: str = "log.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def error(path: Path, options: ReadOptions | None = None) -> str:
    """The LogError message for ``path``; it must name the file and be one line."""
    with pytest.raises(LogError) as caught:
        read_log(path, options)
    message = str(caught.value)
    assert message.startswith(str(path)) and "\n" not in message
    return message


# --- units -----------------------------------------------------------------------------

# (channel, unit, value in the file, expected SI) for every unit of CONTRACT.md §2.
UNIT_CASES = [
    ("time", "s", 2.5, 2.5),
    ("time", "ms", 2500.0, 2.5),
    ("valve_cmd", "V", 4.5, 4.5),
    ("valve_cmd", "mV", 4500.0, 4.5),
    ("position", "m", 0.1, 0.1),
    ("position", "mm", 100.0, 0.1),
    ("pressure_p", "Pa", 4e5, 4e5),
    ("pressure_n", "kPa", 400.0, 4e5),
    ("supply_pressure", "bar", 6.0, 6e5),
    ("pressure_p", "MPa", 0.6, 6e5),
    ("pressure_p", "psi", 100.0, 100 * PSI),
    ("pressure_p", "kPag", 300.0, 3e5 + ATM),
    ("pressure_n", "barg", 5.0, 5e5 + ATM),
    ("supply_pressure", "psig", 80.0, 80 * PSI + ATM),
    ("acceleration", "m/s^2", 3.0, 3.0),
    ("acceleration", "g", 2.0, 2 * 9.80665),
    ("velocity", "m/s", 0.2, 0.2),
    ("velocity", "mm/s", 200.0, 0.2),
    ("rod_force", "N", 150.0, 150.0),  # a load cell on the rod (friction tests)
    ("rod_force", "kN", 0.15, 150.0),
]


@pytest.mark.parametrize("channel, unit, value, si", UNIT_CASES)
def test_every_unit_converts_to_si(tmp_path, channel, unit, value, si):
    if channel == "time":
        path = write(tmp_path, f"time[{unit}]\n{value}\n{2 * value}\n")
        assert read_log(path).time_s == pytest.approx([si, 2 * si], rel=1e-12)
    else:
        path = write(tmp_path, f"time[s],{channel}[{unit}]\n0,{value}\n0.001,{value}\n")
        assert read_log(path).actuator()[channel] == pytest.approx([si, si], rel=1e-12)


def test_cell_without_unit_is_si(tmp_path):
    path = write(tmp_path, "time,position,pressure_p\n0,0.05,300000\n0.01,0.06,300000\n")
    log = read_log(path)
    assert log.actuator()["position"] == pytest.approx([0.05, 0.06])
    assert log.sample_rate_hz == pytest.approx(100)


# --- metadata, actuators, notes -------------------------------------------------------

CONTRACT_EXAMPLE = """\
# rig: H1
# actuator: axis-1
# valve_null_V: 5.0
# sample_rate_Hz: 1000
# operator: J. Doe
# a free comment without a key
time[s],valve_cmd[V],position[mm],pressure_p[kPa],pressure_n[kPa],acceleration[m/s^2]
0.0000,4.5181,100.0000,386.230,432.617,-0.056
0.0010,4.5190,100.0100,386.300,432.600,-0.050
0.0020,4.5200,100.0200,386.400,432.500,-0.040
"""


def test_contract_example_with_metadata(tmp_path):
    log = read_log(write(tmp_path, CONTRACT_EXAMPLE))
    assert log.metadata == {
        "rig": "H1",
        "actuator": "axis-1",
        "valve_null_V": "5.0",
        "sample_rate_Hz": "1000",
        "operator": "J. Doe",
    }
    assert log.valve_null_v == 5.0
    assert list(log.actuators) == ["axis-1"]
    axis = log.actuator("axis-1")
    assert axis.channels == ["valve_cmd", "position", "pressure_p", "pressure_n", "acceleration"]
    assert axis["pressure_p"][0] == pytest.approx(386_230.0)
    assert axis.time_s is log.time_s
    assert log.notes == [] and log.gaps == []


def test_repeated_metadata_key_is_noted(tmp_path):
    log = read_log(write(tmp_path, "# rig: A\n# rig: B\ntime[s]\n0\n1\n"))
    assert log.metadata["rig"] == "B"
    assert any("line 2" in note and "rig" in note for note in log.notes)


def test_unprefixed_channels_default_actuator(tmp_path):
    log = read_log(write(tmp_path, "time[s],position[mm]\n0,1\n1,2\n"))
    assert list(log.actuators) == [DEFAULT_ACTUATOR]
    assert read_log(log.source, ReadOptions(actuator="cyl-7")).actuator("cyl-7").has("position")


def test_prefix_form_several_actuators(tmp_path):
    header = "time[ms],axis-1.position[mm],axis-2.position[mm],axis-2.pressure_p[bar],axis-3.valve_cmd[V],position[m]"
    text = f"# actuator: main\n{header}\n0,10,20,3,5,0.5\n1,11,21,3.1,5.1,0.6\n"
    log = read_log(write(tmp_path, text))
    assert list(log.actuators) == ["axis-1", "axis-2", "axis-3", "main"]
    assert log.actuator("axis-2")["position"] == pytest.approx([0.020, 0.021])
    assert log.actuator("axis-2")["pressure_p"] == pytest.approx([3e5, 3.1e5])
    assert log.actuator("axis-3").channels == ["valve_cmd"]
    assert log.actuator("main")["position"] == pytest.approx([0.5, 0.6])
    assert all(actuator.time_s is log.time_s for actuator in log.actuators.values())
    assert any(note.startswith("actuator 'axis-3': channels present: valve_cmd; missing:") for note in log.notes)


def test_unknown_columns_are_ignored_with_a_note(tmp_path):
    log = read_log(write(tmp_path, "time[s],foo,temperature[C],position[mm]\n0,1,20,5\n1,2,21,6\n"))
    assert "ignored column 'foo'" in log.notes
    assert "ignored column 'temperature[C]'" in log.notes
    assert log.actuator().channels == ["position"]


def test_prefixed_time_is_ignored_with_a_reason(tmp_path):
    log = read_log(write(tmp_path, "time[s],axis-1.time[s],axis-1.position[mm]\n0,0,1\n1,1,2\n"))
    assert any("axis-1.time[s]" in note and "shared" in note for note in log.notes)


def test_missing_channels_note(tmp_path):
    log = read_log(write(tmp_path, "time[s],position[mm],pressure_p[kPa]\n0,1,300\n1,2,300\n"))
    assert "channels present: position, pressure_p; missing: valve_cmd, pressure_n, acceleration" in log.notes


def test_time_only_log_has_one_empty_actuator(tmp_path):
    log = read_log(write(tmp_path, "# actuator: x\ntime[s]\n0\n1\n"))
    assert list(log.actuators) == ["x"] and log.actuator().channels == []


def test_sample_rate_metadata_mismatch_is_a_note(tmp_path):
    log = read_log(write(tmp_path, "# sample_rate_Hz: 500\ntime[s],position[mm]\n0,1\n0.001,2\n0.002,3\n"))
    assert any("sample_rate_Hz 500" in note and "1000 Hz" in note for note in log.notes)
    consistent = read_log(write(tmp_path, "# sample_rate_Hz: 1010\ntime[s]\n0\n0.001\n", "ok.csv"))
    assert consistent.notes == ["channels present: none; missing: valve_cmd, position, pressure_p, pressure_n, acceleration"]


# --- CSV dialects ------------------------------------------------------------------------


def test_semicolon_and_decimal_comma(tmp_path):
    path = write(tmp_path, "time[s];position[mm]\n0,0;1,5\n0,1;2,5\n")
    log = read_log(path, ReadOptions(decimal=","))
    assert log.actuator()["position"] == pytest.approx([0.0015, 0.0025])


def test_tab_delimited_crlf_and_bom(tmp_path):
    path = tmp_path / "log.tsv"
    path.write_bytes("\ufefftime[s]\tposition[mm]\r\n0\t1\r\n0.5\t2\r\n".encode())
    assert read_log(path).actuator()["position"] == pytest.approx([0.001, 0.002])


def test_thousands_separator(tmp_path):
    path = write(tmp_path, "time[ms];pressure_p[Pa]\n0;101.325,5\n1.000;200.000,0\n", "t.csv")
    log = read_log(path, ReadOptions(decimal=",", thousands="."))
    assert log.time_s == pytest.approx([0.0, 1.0])
    assert log.actuator()["pressure_p"] == pytest.approx([101325.5, 200000.0])


def test_thousands_equal_to_decimal_takes_the_last_mark_as_decimal(tmp_path):
    path = write(tmp_path, "0.000;7.315\n1.000.000;7.300\n2.000.500;7.1\n", "z.csv")
    mapping = parse_map(["time=col0:ms", "pressure_p=col1:barg"])
    log = read_log(path, ReadOptions(delimiter=";", header=False, thousands=".", channel_map=mapping))
    assert log.time_s == pytest.approx([0.0, 1.0, 2.0005])
    assert log.actuator()["pressure_p"] == pytest.approx([7.315e5 + ATM, 7.3e5 + ATM, 7.1e5 + ATM])


def test_blank_lines_are_skipped_and_lines_still_counted(tmp_path):
    path = write(tmp_path, "time[s],position[mm]\n0,1\n\n0.001,2\n\r\n0.002,x\n\n")
    assert "line 6, column 'position[mm]'" in error(path)
    ok = write(tmp_path, "time[s],position[mm]\n\n0,1\n\n0.001,2\n\n\n", "ok.csv")
    assert read_log(ok).actuator()["position"] == pytest.approx([0.001, 0.002])


# --- missing values and gaps ------------------------------------------------------------


def test_nan_runs_become_gaps_never_interpolated(tmp_path):
    rows = ["time[s],position[mm],pressure_p[kPa]"]
    for i in range(10):
        position = "" if i in (2, 3, 4) else str(i)
        pressure = "nan" if i in (0, 9) else "300"
        rows.append(f"{i * 0.1:.1f},{position},{pressure}")
    log = read_log(write(tmp_path, "\n".join(rows) + "\n"))
    position = log.actuator()["position"]
    assert np.isnan(position[2:5]).all() and np.isfinite(np.delete(position, [2, 3, 4])).all()
    assert log.gaps == [
        Gap(DEFAULT_ACTUATOR, "pressure_p", 0.0, 0.0, 1),
        Gap(DEFAULT_ACTUATOR, "position", 0.2, 0.4, 3),
        Gap(DEFAULT_ACTUATOR, "pressure_p", 0.9, 0.9, 1),
    ]


def test_hole_in_time_is_a_time_gap_for_every_actuator(tmp_path):
    text = "time[ms],a.position[mm],b.position[mm]\n0,1,1\n1,1,1\n2,1,1\n10,1,1\n11,1,1\n"
    log = read_log(write(tmp_path, text))
    assert log.gaps == [Gap("a", "time", 0.002, 0.010, 7), Gap("b", "time", 0.002, 0.010, 7)]
    assert any("1 recording gap" in note and "8 ms" in note for note in log.notes)
    # A larger gap_factor turns the same hole into irregular sampling.
    assert "irregular sampling" in error(log.source, ReadOptions(gap_factor=10))


# --- errors ---------------------------------------------------------------------------


def test_error_no_time_channel(tmp_path):
    message = error(write(tmp_path, "position[mm],pressure_p[kPa]\n1,2\n3,4\n"))
    assert "no time channel" in message and "'position[mm]'" in message and "--map time=" in message


def test_error_time_not_increasing(tmp_path):
    message = error(write(tmp_path, "# rig: A\ntime[ms],position[mm]\n0,1\n1,2\n2,2\n1.5,3\n"))
    assert "line 6" in message and "not strictly increasing" in message
    assert "2 ms at line 5" in message and "then 1.5 ms" in message


def test_error_repeated_time(tmp_path):
    assert "line 4: time not strictly increasing: 1 s at line 3, then 1 s" in error(
        write(tmp_path, "time[s]\n0\n1\n1\n")
    )


def test_error_unknown_unit_lists_accepted(tmp_path):
    message = error(write(tmp_path, "# rig: A\ntime[s],pressure_p[atm]\n0,1\n1,1\n"))
    assert "line 2, column 'pressure_p[atm]'" in message and "unknown unit 'atm'" in message
    assert "accepted: Pa, kPa, bar, MPa, psi, kPag, barg, psig" in message


def test_error_unit_near_miss_is_suggested(tmp_path):
    assert "did you mean 'kPa'" in error(write(tmp_path, "time[s],pressure_p[KPA]\n0,1\n1,1\n"))


def test_error_unit_of_wrong_quantity(tmp_path):
    message = error(write(tmp_path, "time[s],position[kPa]\n0,1\n1,1\n"))
    assert "column 'position[kPa]'" in message and "pressure" in message and "accepted: m, mm" in message
    assert "line 1" in error(write(tmp_path, "time[V]\n0\n1\n", "t.csv"))


def test_error_duplicated_channel(tmp_path):
    message = error(write(tmp_path, "time[s],position[mm],position[m]\n0,1,1\n1,1,1\n"))
    assert "duplicated channel position" in message and "'position[m]'" in message and "'position[mm]'" in message
    prefixed = error(write(tmp_path, "# actuator: a\ntime,a.position,position\n0,1,1\n1,1,1\n", "p.csv"))
    assert "duplicated channel position of actuator 'a'" in prefixed
    assert "duplicated channel time" in error(write(tmp_path, "time[s],time[ms]\n0,0\n1,1000\n", "t.csv"))


def test_error_non_numeric_cell(tmp_path):
    message = error(write(tmp_path, "# rig: A\ntime[s],position[mm]\n0,1\n1,2\n2,1.2.3\n"))
    assert "line 5, column 'position[mm]'" in message and "not a number: '1.2.3'" in message


def test_error_decimal_comma_gets_a_hint(tmp_path):
    message = error(write(tmp_path, "time[s];position[mm]\n0;1,5\n1;2,5\n"))
    assert "line 2" in message and "'1,5'" in message and "--decimal" in message


def test_error_non_finite_values(tmp_path):
    assert "line 3, column 'position[mm]': inf mm is not a finite number" in error(
        write(tmp_path, "time[s],position[mm]\n0,1\n1,inf\n")
    )
    assert "line 3, column 'time[s]': time is empty" in error(write(tmp_path, "time[s],position\n0,1\n,2\n2,3\n", "t.csv"))


def test_error_irregular_sampling_says_how_irregular(tmp_path):
    times = [0, 100, 190, 300, 400]  # one interval 10 % short
    path = write(tmp_path, "time[ms]\n" + "\n".join(map(str, times)) + "\n")
    message = error(path)
    assert "line 4" in message and "irregular sampling" in message
    assert "intervals 90–110 ms around a median of 100 ms (max deviation 10.0%)" in message
    assert "tolerance 5.0%" in message and "--sample-tolerance" in message
    assert read_log(path, ReadOptions(sample_tolerance=0.15)).sample_rate_hz == pytest.approx(10)


def test_error_empty_and_header_only(tmp_path):
    assert error(write(tmp_path, "", "empty.csv")).endswith("empty file")
    assert error(write(tmp_path, "\n\n  \n", "blank.csv")).endswith("empty file")
    assert "line 2: no data rows after the header" in error(write(tmp_path, "# rig: A\ntime[s]\n\n", "h.csv"))
    assert "no header line" in error(write(tmp_path, "# rig: A\n", "m.csv"))
    assert "only 1 sample" in error(write(tmp_path, "time[s]\n0\n", "one.csv"))


def test_error_ragged_rows(tmp_path):
    short = error(write(tmp_path, "time[s],position[mm],pressure_p\n0,1,2\n1,2\n2,3,4\n"))
    assert "line 3: ragged row: 2 fields, expected 3" in short
    long = error(write(tmp_path, "time[s],position[mm]\n0,1\n1,2,3\n2,3\n", "long.csv"))
    assert "line 3: ragged row: 3 fields, expected 2" in long
    # A short row and a long row must not cancel out.
    both = error(write(tmp_path, "time,position,valve_cmd\n0,1,2\n1,2\n2,3,4,5\n", "both.csv"))
    assert "line 3: ragged row" in both
    first_long = error(write(tmp_path, "time,position\n0,1,2\n1,2\n2\n", "first.csv"))
    assert "line 2: ragged row: 3 fields, expected 2" in first_long


def test_error_headerless_file_explains_what_to_do(tmp_path):
    path = write(tmp_path, "0.000;3.658;7.315\n100.000;3.657;7.315\n")
    message = error(path)
    assert "line 1" in message and "header=False" in message and "col0" in message
    assert "--map time=col0" in error(path, ReadOptions(header=False))


def test_error_mapped_source_missing_lists_columns(tmp_path):
    path = write(tmp_path, "t,desl\n0,1\n1,2\n")
    message = error(path, ReadOptions(channel_map=parse_map(["time=t:s", "position=x:mm"])))
    assert "--map position=x:mm" in message and "no column 'x'" in message and "'t', 'desl'" in message


def test_error_malformed_header_unit(tmp_path):
    assert "malformed unit" in error(write(tmp_path, "time[s],position[mm\n0,1\n1,2\n"))


def test_error_bad_numeric_metadata(tmp_path):
    assert "line 2: valve_null_V 'five' is not a number" in error(
        write(tmp_path, "# rig: A\n# valve_null_V: five\ntime[s]\n0\n1\n")
    )


def test_error_missing_file_and_unknown_suffix(tmp_path):
    assert error(tmp_path / "nope.csv").endswith("no such file")
    assert "unknown log format '.xls'" in error(write(tmp_path, "x", "log.xls"))


def test_binary_garbage_is_a_log_error(tmp_path):
    path = tmp_path / "junk.csv"
    path.write_bytes(bytes(range(256)) * 4)
    error(path)


# --- --map -----------------------------------------------------------------------------


def test_parse_map_grammar():
    mapping = parse_map(["time=t:ms", "axis-2.position = col3 : mm", "pressure_p=Druck"])
    assert isinstance(mapping, ChannelMap) and len(mapping) == 3
    time, position, pressure = mapping
    assert (time.channel, time.source, time.unit, time.actuator) == ("time", "t", "ms", None)
    assert (position.channel, position.source, position.unit, position.actuator) == ("position", "col3", "mm", "axis-2")
    assert position.target == "axis-2.position"
    assert (pressure.source, pressure.unit) == ("Druck", None)


@pytest.mark.parametrize(
    "items, problem",
    [
        (["position"], "expected CHANNEL=SOURCE"),
        (["pos=desl"], "unknown channel 'pos'"),
        (["axis-1.time=t"], "time is shared"),
        (["position=desl:kPa"], "accepted: m, mm"),
        (["position=desl:furlong"], "unknown unit 'furlong'"),
        (["time=t", "time=u"], "already mapped"),
        (["position=:mm"], "no source column"),
    ],
)
def test_parse_map_errors_are_usage_errors(items, problem):
    with pytest.raises(UsageError, match=problem):
        parse_map(items)


def test_map_by_label_base_name_and_position(tmp_path):
    path = write(tmp_path, "Zeit[ms],Weg[mm],Druck,junk\n0,10,2,a\n1,20,3,b\n")
    options = ReadOptions(channel_map=parse_map(["time=Zeit", "position=Weg[mm]", "pressure_p=col2:barg"]))
    log = read_log(path, options)
    assert log.time_s == pytest.approx([0, 0.001])  # unit taken from the header cell
    assert log.actuator()["position"] == pytest.approx([0.01, 0.02])
    assert log.actuator()["pressure_p"] == pytest.approx([2e5 + ATM, 3e5 + ATM])
    assert "ignored column 'junk'" in log.notes


def test_map_with_actuator_prefix_and_override(tmp_path):
    path = write(tmp_path, "time[s],position[mm],x3\n0,1,5\n1,2,6\n")
    log = read_log(path, ReadOptions(channel_map=parse_map(["axis-2.position=x3:mm", "position=x3:m"])))
    assert log.actuator("axis-2")["position"] == pytest.approx([0.005, 0.006])
    assert log.actuator(DEFAULT_ACTUATOR)["position"] == pytest.approx([5, 6])
    assert any("'position[mm]'" in note and "--map" in note for note in log.notes)


def test_map_ambiguous_source(tmp_path):
    path = write(tmp_path, "time[s],p,p\n0,1,2\n1,1,2\n")
    message = error(path, ReadOptions(channel_map=parse_map(["pressure_p=p:bar"])))
    assert "several columns are named 'p' (col1, col2)" in message


def test_bad_options_are_usage_errors():
    with pytest.raises(UsageError):
        ReadOptions(delimiter=";;")
    with pytest.raises(UsageError):
        ReadOptions(delimiter=",", decimal=",")
    with pytest.raises(UsageError):
        ReadOptions(sample_tolerance=-1)
    with pytest.raises(UsageError):
        ReadOptions(gap_factor=1)


# --- writer and round trips -------------------------------------------------------------


def synthetic_log(actuators: tuple[str, ...] = ("axis-1",), n: int = 2000, rate: float = 1000.0) -> Log:
    time = np.arange(n) / rate
    rng = np.random.default_rng(1)
    logs = {}
    for k, name in enumerate(actuators):
        signals = {
            "valve_cmd": 5 + np.sin(time + k),
            "position": 0.1 + 0.05 * np.sin(time),
            "pressure_p": 4e5 + 1e4 * rng.standard_normal(n),
            "pressure_n": 3e5 + 1e4 * np.cos(time),
            "acceleration": rng.standard_normal(n),
        }
        signals["position"][10:15] = np.nan
        logs[name] = ActuatorLog(name, time, signals)
    return Log("synthetic", time, logs, {"rig": "H1", "valve_null_V": "5.0", "note": "healthy run"})


def assert_same_log(back: Log, original: Log, tolerances: dict[str, float]) -> None:
    np.testing.assert_allclose(back.time_s, original.time_s, atol=1e-6)
    assert list(back.actuators) == list(original.actuators)
    for name, actuator in original.actuators.items():
        assert back.actuator(name).channels == actuator.channels
        for channel, values in actuator.signals.items():
            np.testing.assert_allclose(back.actuator(name)[channel], values, atol=tolerances.get(channel, 0), equal_nan=True)
    assert original.metadata.items() <= back.metadata.items()


CSV_TOLERANCE = {"valve_cmd": 5e-6, "position": 5e-8, "pressure_p": 0.5, "pressure_n": 0.5, "acceleration": 5e-5}


def test_csv_round_trip_single_actuator(tmp_path):
    log = synthetic_log()
    path = tmp_path / "out.csv"
    write_log(log, path)
    lines = path.read_text().splitlines()
    assert lines[:4] == ["# rig: H1", "# actuator: axis-1", "# valve_null_V: 5.0", "# sample_rate_Hz: 1000"]
    assert lines[5] == "time[s],valve_cmd[V],position[mm],pressure_p[kPa],pressure_n[kPa],acceleration[m/s^2]"
    back = read_log(path)
    assert_same_log(back, log, CSV_TOLERANCE)
    assert back.metadata["actuator"] == "axis-1" and back.metadata["note"] == "healthy run"
    assert [gap for gap in back.gaps if gap.channel == "position"] == [Gap("axis-1", "position", 0.010, 0.014, 5)]


def test_csv_round_trip_several_actuators_in_other_units(tmp_path):
    log = synthetic_log(("axis-1", "axis-2", "axis-3"))
    path = tmp_path / "out.csv"
    write_log(log, path, {"time": "ms", "position": "m", "pressure_p": "barg", "pressure_n": "psi"})
    header = next(line for line in path.read_text().splitlines() if not line.startswith("#"))
    assert header.startswith("time[ms],axis-1.valve_cmd[V],axis-1.position[m],axis-1.pressure_p[barg],axis-1.pressure_n[psi]")
    assert "axis-3.acceleration[m/s^2]" in header
    assert_same_log(read_log(path), log, CSV_TOLERANCE)


def test_csv_writer_keeps_precision_compactly(tmp_path):
    time = np.array([0.0, 0.001, 0.002])
    signals = {"position": np.array([0.1, 0.10012345678, 0.2]), "pressure_p": np.array([386230.4, 1e5, 2e5])}
    path = tmp_path / "c.csv"
    write_log(Log("c", time, {"a": ActuatorLog("a", time, signals)}), path)
    rows = path.read_text().splitlines()[-3:]
    assert rows == ["0,100,386.23", "0.001,100.1235,100", "0.002,200,200"]


def test_parquet_round_trip_with_metadata(tmp_path):
    log = synthetic_log(("axis-1", "axis-2"))
    path = tmp_path / "out.parquet"
    write_log(log, path)
    table = pq.read_table(path)
    assert table.column_names[:3] == ["time[s]", "axis-1.valve_cmd[V]", "axis-1.position[mm]"]
    assert all(field.type == pa.float64() for field in table.schema)
    assert json.loads(table.schema.metadata[b"pneudiag.metadata"])["rig"] == "H1"
    assert_same_log(read_log(path), log, {})


def test_writer_rejects_bad_suffix_and_units(tmp_path):
    with pytest.raises(UsageError):
        write_log(synthetic_log(), tmp_path / "x.mat")
    with pytest.raises(UsageError, match="accepted: m, mm"):
        write_log(synthetic_log(), tmp_path / "x.csv", {"position": "kPa"})
    with pytest.raises(UsageError):
        write_log(synthetic_log(("a,b", "c")), tmp_path / "x.csv")


def test_writer_is_atomic_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "keep.csv"
    path.write_text("old")

    def fail_midway(table, out, options):
        out.write(b"0,1,2\n")
        raise OSError("disk full")

    monkeypatch.setattr("pyarrow.csv.write_csv", fail_midway)  # io.write imports pyarrow.csv when it writes
    with pytest.raises(OSError):
        write_log(synthetic_log(), path)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["keep.csv"]


def test_writer_rejects_unwritable_metadata(tmp_path):
    log = synthetic_log()
    log.metadata["bad:key"] = "x"
    with pytest.raises(UsageError, match="bad:key"):
        write_log(log, tmp_path / "x.csv")


# --- Parquet ---------------------------------------------------------------------------


def test_parquet_errors(tmp_path):
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    assert "not a readable Parquet file" in error(junk)

    strings = tmp_path / "s.parquet"
    pq.write_table(pa.table({"time[s]": [0.0, 1.0, 2.0], "position[mm]": ["1", "2", "x"]}), strings)
    assert "row 3, column 'position[mm]': not a number: 'x'" in error(strings)

    meta = tmp_path / "m.parquet"
    table = pa.table({"time[s]": [0.0, 1.0]}).replace_schema_metadata({b"pneudiag.metadata": b"[1, 2"})
    pq.write_table(table, meta)
    assert "metadata" in error(meta)


def test_parquet_foreign_file_with_map(tmp_path):
    path = tmp_path / "f.pq"
    pq.write_table(pa.table({"ts": [0, 10, 20], "x": [1.0, None, 3.0]}), path)
    log = read_log(path, ReadOptions(channel_map=parse_map(["time=ts:ms", "position=x:mm"])))
    assert log.time_s == pytest.approx([0, 0.01, 0.02])
    assert log.gaps == [Gap(DEFAULT_ACTUATOR, "position", 0.01, 0.01, 1)]


# --- MATLAB ----------------------------------------------------------------------------


def test_mat_canonical_names_are_si(tmp_path):
    path = tmp_path / "c.mat"
    scipy.io.savemat(path, {"time": np.arange(5) * 0.01, "position": np.linspace(0, 0.1, 5)[:, None], "Ts": 0.01})
    log = read_log(path)
    assert log.actuator()["position"] == pytest.approx(np.linspace(0, 0.1, 5))
    assert "ignored variable 'Ts' (1×1, not a vector)" in log.notes


def test_mat_simulink_structure_with_time(tmp_path):
    path = tmp_path / "xpc.mat"
    n = 50
    values = np.column_stack([np.full(n, 4.5), np.linspace(10, 20, n), np.full(n, 3.0)])
    scipy.io.savemat(path, {"S": {"time": np.arange(n)[:, None] * 1e-3, "signals": {"values": values, "label": "x"}}})
    mapping = parse_map(["time=S.time:s", "valve_cmd=S.signals.values(1)", "position=S.signals.values(2):mm"])
    log = read_log(path, ReadOptions(channel_map=mapping))
    assert log.sample_rate_hz == pytest.approx(1000)
    assert log.actuator()["position"][-1] == pytest.approx(0.020)
    assert "ignored variable 'S.signals.values(3)'" in log.notes


def test_mat_errors(tmp_path):
    lengths = tmp_path / "l.mat"
    scipy.io.savemat(lengths, {"t": np.arange(10.0), "x": np.arange(9.0)})
    message = error(lengths, ReadOptions(channel_map=parse_map(["time=t:s", "position=x:mm"])))
    assert "variable 't' has 10 samples but variable 'x' has 9" in message

    assert "no time channel among variables" in error(lengths)
    assert "no variable 'tt'" in error(lengths, ReadOptions(channel_map=parse_map(["time=tt:s"])))

    v73 = tmp_path / "v73.mat"
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .".ljust(116) + bytes(8) + b"\x00\x02IM"
    v73.write_bytes(header + b"\x89HDF\r\n\x1a\n" + bytes(64))
    assert "v7.3 (HDF5) files are not supported" in error(v73)

    junk = tmp_path / "junk.mat"
    junk.write_bytes(b"hello" * 20)
    assert "not a readable MATLAB .mat file" in error(junk)


# --- real measurements -----------------------------------------------------------------


def test_festo_mat_with_map(realdata):
    log = read_log(realdata / "festo_cylinder_wbident" / "data.mat", ReadOptions(channel_map=FESTO_MAP))
    assert log.actuator().channels == ["position", "pressure_p"]
    assert len(log.time_s) == 10_000 and log.sample_rate_hz == pytest.approx(1000)
    position = log.actuator()["position"]
    assert position.min() == pytest.approx(0.0167, abs=1e-4) and position.max() == pytest.approx(0.1078, abs=1e-4)
    assert log.actuator()["pressure_p"][0] == 0.0  # plausibility is the analyzer's call, not the reader's
    assert "channels present: position, pressure_p; missing: valve_cmd, pressure_n, acceleration" in log.notes


def test_zillen_aluminium(realdata):
    log = read_log(realdata / "pressure_decay_zillen" / "Aluminium.csv", ZILLEN)
    assert log.duration_s == pytest.approx(151.303)
    assert log.sample_rate_hz == pytest.approx(10)
    pressure = log.actuator()["pressure_p"]
    assert pressure[0] == pytest.approx(7.315e5 + ATM) and pressure[-1] == pytest.approx(7.284e5 + ATM)
    assert "ignored column 'col1'" in log.notes
    # One 267 ms hiccup in the logger: a lost sample, reported as a gap.
    assert [(gap.channel, gap.start_s, gap.end_s) for gap in log.gaps] == [("time", 2.607, 2.874)]


def test_zillen_ultimaker_020(realdata):
    log = read_log(realdata / "pressure_decay_zillen" / "Ultimaker_020.csv", ZILLEN)
    assert log.duration_s == pytest.approx(144.465)
    pressure = log.actuator()["pressure_p"]
    assert pressure[0] == pytest.approx(7.666e5 + ATM) and pressure[-1] < 0.1e5 + ATM  # a gross leak
    assert log.gaps == []


def test_all_zillen_files_load(realdata):
    for path in sorted((realdata / "pressure_decay_zillen").glob("*.csv")):
        log = read_log(path, ZILLEN)
        assert 140 < log.duration_s < 152 and log.actuator().has("pressure_p")


def test_zillen_without_options_says_what_to_do(realdata):
    message = error(realdata / "pressure_decay_zillen" / "Aluminium.csv")
    assert "header=False" in message and "--map" in message


def test_friction_test_file_tab_separated_headerless_irregular(realdata):
    # realdata/friction_zillen: tabs, CRLF, no header, ~100 Hz with jitter and gaps; a load-cell column.
    opts = ReadOptions(delimiter="\t", header=False, sample_tolerance=0.6,
                       channel_map=parse_map(["time=col0:ms", "position=col4:mm", "pressure_p=col5:barg",
                                              "rod_force=col6:N"]))
    log = read_log(realdata / "friction_zillen" / "O-ring_1bar.csv", opts)
    act = log.actuator()
    assert act.n_samples == 7139
    assert act["rod_force"][:3] == pytest.approx([49.749, 49.749, 49.703], abs=1e-9)  # N, as in the file
    assert 40.0 < np.nanmedian(act["rod_force"]) < 60.0  # ~1 bar on 4.9 cm^2 plus friction
    with pytest.raises(LogError, match="irregular sampling"):
        read_log(realdata / "friction_zillen" / "O-ring_1bar.csv", ReadOptions(
            delimiter="\t", header=False, channel_map=opts.channel_map))
