"""Model.load, Model.default and the config properties."""

import pathlib
import shutil

import pytest

import mtft
from conftest import FIXTURES, TINY_WEIGHTS, cli_errors, run_cli


def test_config_properties(tiny_model):
    m = tiny_model
    assert (m.preset, m.variant, m.L, m.T, m.hidden, m.heads) == ("highd", "mtft", 15, 25, 16, 5)
    assert (m.history_len, m.future_len, m.rate_hz) == (15, 25, 5.0)
    assert m.config == {
        "preset": "highd", "variant": "mtft", "history_len": 15, "future_len": 25,
        "hidden": 16, "heads": 5, "dropout": 0.15, "align_heading": False,
    }
    assert m.parameter_count > 0
    assert pathlib.Path(m.path) == TINY_WEIGHTS
    assert "preset='highd'" in repr(m)


def test_pth_checkpoint_loads_with_its_preset(tiny_model, tiny_case):
    pth = FIXTURES / "tiny" / "tiny.pth"
    with pytest.raises(ValueError, match="preset"):
        mtft.Model.load(pth)
    m = mtft.Model.load(pth, preset="highd")
    assert m.hidden == 16
    h, o, s = tiny_case["history"], tiny_case["observed"], tiny_case["scene_sizes"]
    assert (m.predict(h, o, s) == tiny_model.predict(h, o, s)).all()


def test_load_errors_match_the_cli(mtft_bin, tmp_path):
    bad = FIXTURES / "tiny" / "tiny_bad_shape.pth"
    with pytest.raises(ValueError) as e:
        mtft.Model.load(bad, preset="highd")
    proc = run_cli(mtft_bin, "info", "--weights", bad, "--preset", "highd", check=False)
    assert str(e.value) in cli_errors(proc)
    assert "has shape" in str(e.value)
    with pytest.raises(FileNotFoundError, match="nope.safetensors: No such file"):
        mtft.Model.load(tmp_path / "nope.safetensors")
    with pytest.raises(ValueError, match="unknown preset `mars`"):
        mtft.Model.load(TINY_WEIGHTS, preset="mars")
    with pytest.raises(ValueError, match="unknown variant"):
        mtft.Model.load(TINY_WEIGHTS, variant="x")


def test_default_without_shipped_weights_says_how_to_get_them(monkeypatch, tmp_path):
    monkeypatch.setenv("MTFT_MODELS", str(tmp_path))
    monkeypatch.chdir(tmp_path)  # no ./models here
    package_models = pathlib.Path(mtft.__file__).parent / "models" / "ngsim.safetensors"
    if package_models.exists():
        pytest.skip("this build ships an ngsim model")
    with pytest.raises(FileNotFoundError) as e:
        mtft.Model.default("ngsim")
    msg = str(e.value)
    assert "ngsim.safetensors" in msg and "mtft train" in msg and "mtft import FMSTF_50.pth" in msg
    assert str(tmp_path) in msg
    with pytest.raises(ValueError, match="unknown preset"):
        mtft.Model.default("mars")


def test_default_loads_from_mtft_models_then_dot_models(monkeypatch, tmp_path, tiny_model):
    (tmp_path / "env").mkdir()
    (tmp_path / "models").mkdir()
    shutil.copy(TINY_WEIGHTS, tmp_path / "models" / "highd.safetensors")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MTFT_MODELS", str(tmp_path / "env"))
    m = mtft.Model.default("highd")  # ./models, as the CLI
    assert m.config == tiny_model.config
    assert pathlib.Path(m.path) == pathlib.Path("models") / "highd.safetensors"
    shutil.copy(TINY_WEIGHTS, tmp_path / "env" / "highd.safetensors")
    assert pathlib.Path(mtft.Model.default("highd").path) == tmp_path / "env" / "highd.safetensors"
    # A file of another preset is refused by its recorded config.
    shutil.copy(TINY_WEIGHTS, tmp_path / "env" / "ngsim.safetensors")
    with pytest.raises(ValueError, match="highd"):
        mtft.Model.default("ngsim")


def test_the_package_ships_exactly_the_repositorys_default_models(monkeypatch, tmp_path):
    # The set-up copies models/*.safetensors (argoverse, iargoverse) into the wheel.
    repo_models = pathlib.Path(__file__).resolve().parents[3] / "models"
    shipped = sorted((pathlib.Path(mtft.__file__).parent / "models").glob("*.safetensors"))
    assert [f.name for f in shipped] == sorted(f.name for f in repo_models.glob("*.safetensors"))
    monkeypatch.delenv("MTFT_MODELS", raising=False)
    monkeypatch.chdir(tmp_path)
    for f in shipped:
        m = mtft.Model.default(f.stem)
        assert m.preset == f.stem and pathlib.Path(m.path) == f
        assert m.config["align_heading"] is True  # trained here (README, "The default model")


def test_typed_package():
    package = pathlib.Path(mtft.__file__).parent
    assert (package / "py.typed").exists() and (package / "_mtft.pyi").exists()
    for name in mtft.__all__:
        assert getattr(mtft, name).__doc__ or name == "__version__"
    assert mtft.Model.predict.__doc__ and "GIL" in mtft.Model.predict.__doc__


def test_single_pass_of_the_default_is_the_mean_it_leaves_out():
    # The shipped default is an ensemble: its D = 32 network (each forecast the mean over
    # the scene and its mirror image) and a D = 64 one. single_pass() is one pass of the
    # D = 32 network alone; that network's own file averages the mirror image, which the
    # single pass leaves out.
    import numpy as np

    model = mtft.Model.default("argoverse")
    assert model.config["mirror_average"] is True and model.config["recentre"] is True
    assert model.config["still_baseline"] == "kf-cv"
    one = model.single_pass()
    assert "mirror_average" not in one.config and one.path == model.path
    d32 = mtft.Model.load(FIXTURES.parent / "runs" / "d32-disp-ft" / "model.safetensors")
    rng = np.random.default_rng(0)
    history = rng.uniform(-30, 30, size=(4, model.L, 2)).astype(np.float32)
    history[0, :, 0] = np.linspace(-19, 0, model.L) * 1.2  # the target, along +x
    history[0, :, 1] = 0.3 * np.sin(np.arange(model.L))
    observed = np.ones((4, model.L), dtype=np.uint8)
    sizes = np.array([4])
    flip = history * np.array([1, -1], dtype=np.float32)
    single = one.predict(history, observed, sizes)
    np.testing.assert_array_equal(single, d32.single_pass().predict(history, observed, sizes))
    both = d32.predict(history, observed, sizes)
    assert np.abs(both - single).max() > 1e-3
    mirror_of = one.predict(flip, observed, sizes) * np.array([1, -1], dtype=np.float32)
    np.testing.assert_allclose(both, 0.5 * (single + mirror_of), atol=1e-4)
    np.testing.assert_allclose(d32.predict(flip, observed, sizes) * np.array([1, -1]), both, atol=1e-3)
    # The ensemble's second network moves the forecast, by less than the scene's size.
    ensemble = model.predict(history, observed, sizes)
    assert 1e-3 < np.abs(ensemble - both).max() < 30


def test_an_ensemble_file_predicts_the_mean_of_its_networks(mtft_bin, tmp_path):
    # Two networks that forecast apart: the tiny model, and the same weights averaged
    # over the mirror image (set by `mtft options`), joined by `mtft ensemble`.
    import numpy as np

    mirrored, joined = tmp_path / "mirrored.safetensors", tmp_path / "joined.safetensors"
    run_cli(mtft_bin, "options", TINY_WEIGHTS, "--mirror-average", "on", "-o", mirrored)
    run_cli(mtft_bin, "ensemble", TINY_WEIGHTS, mirrored, "-o", joined)
    a, b, ab = (mtft.Model.load(p) for p in (TINY_WEIGHTS, mirrored, joined))
    case = mtft.read_batch(FIXTURES / "tiny" / "tiny_case.safetensors")
    args = (case["history"], case["observed"], case["scene_sizes"])
    pa, pb, pab = a.predict(*args), b.predict(*args), ab.predict(*args)
    assert np.abs(pa - pb).max() > 1e-2
    np.testing.assert_allclose(pab, 0.5 * (pa + pb), atol=1e-5)
    np.testing.assert_array_equal(ab.single_pass().predict(*args), pa)
    assert ab.hidden == a.hidden and ab.preset == a.preset
    assert [n.get("mirror_average", False) for n in ab.networks] == [False, True]
    assert a.networks == [a.config] and ab.networks[0] == a.config
    assert ab.parameter_count == 2 * a.parameter_count
    assert "networks=2" in repr(ab) and "networks" not in repr(a)
