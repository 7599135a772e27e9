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
    # The shipped default averages each forecast over the scene and its mirror image;
    # single_pass() is one pass of the same weights: it differs, and mirroring a scene
    # whose target drives along +x mirrors the averaged forecast but not the single one.
    import numpy as np

    model = mtft.Model.default("argoverse")
    assert model.config["mirror_average"] is True and model.config["recentre"] is True
    assert model.config["still_baseline"] == "kf-cv"
    one = model.single_pass()
    assert "mirror_average" not in one.config and one.path == model.path
    rng = np.random.default_rng(0)
    history = rng.uniform(-30, 30, size=(4, model.L, 2)).astype(np.float32)
    history[0, :, 0] = np.linspace(-19, 0, model.L) * 1.2  # the target, along +x
    history[0, :, 1] = 0.3 * np.sin(np.arange(model.L))
    observed = np.ones((4, model.L), dtype=np.uint8)
    sizes = np.array([4])
    flip = history * np.array([1, -1], dtype=np.float32)
    both, single = model.predict(history, observed, sizes), one.predict(history, observed, sizes)
    assert np.abs(both - single).max() > 1e-3
    mirror_of = one.predict(flip, observed, sizes) * np.array([1, -1], dtype=np.float32)
    np.testing.assert_allclose(both, 0.5 * (single + mirror_of), atol=1e-4)
    np.testing.assert_allclose(model.predict(flip, observed, sizes) * np.array([1, -1]), both, atol=1e-3)
