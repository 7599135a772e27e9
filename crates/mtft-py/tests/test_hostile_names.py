"""Hostile names and text through the Python package: recordings of the same name,
control characters in ids and cells, mistyped rules, huge ids, the no-scene case."""

import shutil
import xml.etree.ElementTree as ET

import pytest

import mtft
from conftest import LOGS, run_cli


def two_ids(path, a, b):
    """A generic CSV log of two vehicles whose ids are ``a`` and ``b``."""
    lines = ["time,id,x,y"]
    for k in range(30):
        t = k / 10
        lines += [f"{t:.1f},{a},{t * 15:.2f},-5", f"{t:.1f},{b},-{t * 10:.2f},40"]
    path.write_text("\n".join(lines) + "\n")


def test_same_file_is_read_once_and_same_stems_are_named_by_their_folders(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        shutil.copy(LOGS / "argoverse1" / "1.csv", tmp_path / sub / "1.csv")
    a1 = tmp_path / "a" / "1.csv"
    one = mtft.prepare(a1, "argoverse")
    assert set(one["recordings"]) == {"1"}
    both = mtft.prepare([a1, tmp_path, a1], "argoverse")
    assert set(both["recordings"]) == {"a/1", "b/1"}
    assert len(both["scene_sizes"]) == 2 * len(one["scene_sizes"])
    f = mtft.forecast([tmp_path / "a", tmp_path / "b"], at="end", model=None)
    assert sorted(set(f["recordings"])) == ["a/1", "b/1"]


def test_no_scene_is_its_own_value_error_type(tmp_path):
    # One frame, under min_history=2: no scene.
    log = tmp_path / "short.csv"
    log.write_text("\n".join((LOGS / "argoverse1" / "1.csv").read_text().splitlines()[:2]) + "\n")
    with pytest.raises(mtft.NoSceneError) as e:
        mtft.prepare(log, "argoverse", min_history=2, future="optional")
    assert isinstance(e.value, ValueError)
    # A malformed log is a plain ValueError, whatever its path says.
    bad = tmp_path / "no scene could be built"
    bad.mkdir()
    (bad / "1.csv").write_text("time,id,x,y\n0,a,abc,2\n")
    with pytest.raises(ValueError) as e:
        mtft.prepare(bad / "1.csv", "argoverse")
    assert not isinstance(e.value, mtft.NoSceneError)


def test_control_characters_in_messages_are_escaped(tmp_path):
    log = tmp_path / "bad.csv"
    log.write_text("time,id,x,y\n0,a,1,2\n0.1,a,\x1b[2J\x07,2\n")
    with pytest.raises(ValueError) as e:
        mtft.prepare(log, "argoverse")
    msg = str(e.value)
    assert "\x1b" not in msg and "\x07" not in msg, repr(msg)
    assert "\\x1b[2J\\x07" in msg, msg


def test_a_mistyped_target_rule_names_the_closest_one():
    with pytest.raises(ValueError, match="did you mean `dataset`"):
        mtft.prepare(LOGS / "argoverse1" / "1.csv", "argoverse", targets="dataest")
    # ids: a list, or the ids: form.
    text = (LOGS / "argoverse1" / "1.csv").read_text().splitlines()
    track = text[2].split(",")[1]
    a = mtft.prepare(LOGS / "argoverse1" / "1.csv", "argoverse", targets=[track], future="optional")
    b = mtft.prepare(LOGS / "argoverse1" / "1.csv", "argoverse", targets=f"ids:{track}", future="optional")
    assert set(a["target_ids"]) == set(b["target_ids"]) == {track}


def test_an_id_longer_than_256_bytes_is_refused_naming_the_line(tmp_path):
    log = tmp_path / "long.csv"
    two_ids(log, "a", "b")
    with open(log, "a") as f:
        f.write(f"3.0,{'x' * (1 << 20)},1,1\n")
    with pytest.raises(ValueError, match=r"long.csv:62:2 .*at most 256 bytes") as e:
        mtft.prepare(log, "argoverse", future="optional")
    assert len(str(e.value)) < 1000


def test_plots_of_ids_with_control_characters_are_well_formed_xml(mtft_bin, tmp_path):
    log = tmp_path / "ids.csv"
    two_ids(log, "car\x1b[31m", "bus\x01\x0b\x0c")
    svg, js = tmp_path / "p.svg", tmp_path / "p.json"
    run_cli(mtft_bin, "predict", "-i", log, "-m", "cv", "-q", "-o", js, "--plot", svg)
    root = ET.fromstring(svg.read_bytes())
    texts = " ".join(t.text or "" for t in root.iter("{http://www.w3.org/2000/svg}text"))
    assert "car\ufffd[31m" in texts, texts
    svg2 = tmp_path / "q.svg"
    run_cli(mtft_bin, "plot", js, "-o", svg2, "-q")
    ET.fromstring(svg2.read_bytes())
