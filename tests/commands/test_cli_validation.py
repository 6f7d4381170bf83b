"""Mistakes are one-line errors (exit 2) reported before JAX is imported; --help is fast; flags are consistent.

Time bounds are generous (a shared 2-core CI machine); the measured figures are in the change's report.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from voxdet_jax.cli import build_parser, main

ERROR_SECONDS = 10.0  # generous: the real figures are ~0.3-1.5 s at load 10 on 2 cores
HELP_SECONDS = 5.0  # generous: the real figures are ~0.1-0.3 s
GRID = (256, 256, 32)  # the file grid of tiny_synthetic (64x64x8 labels, downsample 4)


def _cli(args, cwd=None):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "voxdet_jax.cli", *args], capture_output=True, text=True, cwd=cwd)
    return p.returncode, p.stdout, p.stderr, time.perf_counter() - t0


def _tree(root: Path, frames=(("00", "000000"), ("08", "000000")), grid=GRID) -> Path:
    """A SemanticKITTI-layout tree whose files have the right sizes (sparse: the contents are never read)."""
    x, y, z = grid
    for seq, frame in frames:
        vox, velo = root / "sequences" / seq / "voxels", root / "sequences" / seq / "velodyne"
        vox.mkdir(parents=True, exist_ok=True)
        velo.mkdir(parents=True, exist_ok=True)
        for ext, size in (("bin", x * y * z // 8), ("invalid", x * y * z // 8), ("label", x * y * z * 2)):
            with open(vox / f"{frame}.{ext}", "wb") as f:
                f.truncate(size)
        with open(velo / f"{frame}.bin", "wb") as f:
            f.truncate(16 * 1000)
    return root


@pytest.fixture
def mistakes(tmp_path):
    """(argv, expected start of the error line, a fragment it must contain)."""
    afile = tmp_path / "afile"
    afile.write_text("x")
    nock = tmp_path / "nock"
    nock.mkdir()
    emptyck = tmp_path / "emptyck"
    (emptyck / "checkpoints" / "latest" / "5.orbax-checkpoint-tmp-1").mkdir(parents=True)  # never committed
    from voxdet_jax.configs import get_experiment

    (emptyck / "config.json").write_text(get_experiment("tiny_synthetic").to_json())
    truncated = _tree(tmp_path / "truncated")
    with open(truncated / "sequences" / "00" / "voxels" / "000000.label", "r+b") as f:
        f.truncate(1000)
    return [
        (["train", "--set", "train.stepz=3"], "train", "--set train.stepz: unknown key"),
        (["train", "--set", "train.steps=abc"], "train", "--set train.steps: cannot parse 'abc' as int"),
        (["train", "--set", "train.steps"], "train", "--set expects key=value"),
        (["train", "--set", "model.channels=-1"], "train", "channels"),
        (["train", "--set", "data.nonfinite_points=keep"], "train", "data.nonfinite_points must be one of"),
        (["train", "--preset", "nope"], "train", "--preset: unknown preset 'nope'"),
        (["train", "--data", str(tmp_path / "missing")], "train", "--data"),
        (["train", "--data", str(truncated)], "train", "000000.label' has 1000 bytes"),
        (["train", "--workdir", str(afile)], "train", "--workdir"),
        (["evaluate", "--ckpt", str(nock)], "evaluate", "--ckpt"),
        (["evaluate", "--ckpt", str(afile)], "evaluate", "expected a work directory, got a file"),
        (["evaluate", "--ckpt", str(emptyck)], "evaluate", "no committed checkpoint"),
        (["predict", "--ckpt", str(emptyck), "--out", str(tmp_path / "p")], "predict", "no committed checkpoint"),
        (["parity", "--ckpt", str(emptyck), "--reference", str(afile)], "parity", "no committed checkpoint"),
        (["parity", "--ckpt", str(emptyck), "--reference", "missing.npz"], "parity", "--reference"),
        (["voxnt", "--labels", str(tmp_path / "missing.npy")], "voxnt", "--labels: "),
        (["synth", "--out", str(tmp_path / "s"), "--sequences", "bad"], "synth", "--sequences: expected"),
        (
            ["convert", "--from-torch", "missing.npz", "--preset", "tiny_synthetic", "--out", "x"],
            "convert",
            "--from-torch: 'missing.npz' not found",
        ),  # fmt: skip
        (["convert", "--to-torch", str(emptyck), "--out", str(tmp_path / "o.npz")], "convert", "--to-torch"),
        (
            ["render", "--labels", str(afile), "--pred", "missing", "--out", "x.png"],
            "render",
            "--pred: 'missing' not found",
        ),
    ]


def test_mistakes_are_one_line_errors_fast(mistakes, tmp_path):
    slow = []
    for argv, command, fragment in mistakes:
        rc, _, err, seconds = _cli(argv, cwd=tmp_path)
        assert rc == 2, (argv, err)
        assert err.startswith(f"voxdet-jax {command}: error: ") and err.count("\n") == 1, (argv, err)
        assert fragment in err, (argv, err)
        assert "Traceback" not in err
        if seconds > ERROR_SECONDS:
            slow.append((argv, round(seconds, 1)))
    assert not slow, slow
    assert not (tmp_path / "runs").exists() and not (tmp_path / "x").exists()


def test_mistakes_fail_before_jax_is_imported(mistakes, tmp_path):
    """One interpreter runs every mistaken command through ``main`` and records whether JAX got imported."""
    script = (
        "import json, sys\n"
        "from voxdet_jax.cli import main\n"
        "out = []\n"
        "for argv in json.loads(sys.argv[1]):\n"
        "    out.append([main(argv), 'jax' in sys.modules, 'flax' in sys.modules, 'orbax' in sys.modules])\n"
        "print(json.dumps(out))\n"
    )
    argvs = [argv for argv, _, _ in mistakes]
    p = subprocess.run([sys.executable, "-c", script, json.dumps(argvs)], capture_output=True, text=True,
                       cwd=tmp_path, check=True)  # fmt: skip
    results = json.loads(p.stdout.strip().splitlines()[-1])
    for argv, (rc, jax_loaded, flax_loaded, orbax_loaded) in zip(argvs, results, strict=True):
        assert rc == 2, argv
        assert not (jax_loaded or flax_loaded or orbax_loaded), argv


def test_help_is_fast_and_lists_presets_and_set_keys():
    _, found = build_parser()
    for args in [["--help"]] + [[name, "--help"] for name in found]:
        rc, out, _, seconds = _cli(args)
        assert rc == 0 and "usage: voxdet-jax" in out, args
        assert seconds < HELP_SECONDS, (args, seconds)
    rc, out, _, _ = _cli(["train", "--help"])
    from voxdet_jax.configs import preset_names

    flat = " ".join(out.split())
    assert all(name in flat for name in preset_names())
    for key in ("train.steps", "model.num_inst_layer", "data.batch_size", "train.max_eval_batches"):
        assert key in flat, key
    assert "--preset PRESET, --config PRESET" in out


def test_no_command_prints_usage_and_exits_2():
    rc, out, err, _ = _cli([])
    assert rc == 2 and out == ""
    assert err.startswith("usage: voxdet-jax") and "a command is required: " in err and "train" in err


def _parse(argv):
    parser, found = build_parser()
    args = parser.parse_args(argv)
    return found[args.command], args


def test_preset_flag_alias_and_default_workdir_follow_the_preset():
    train, args = _parse(["train"])
    cfg, workdir = train.validate(args)
    assert cfg.name == "tiny_synthetic" and workdir == "runs/tiny_synthetic"
    _, args = _parse(["train", "--preset", "synthetic_study"])
    cfg2, workdir2 = train.validate(args)
    assert cfg2.name == "synthetic_study" and workdir2 == "runs/synthetic_study" != workdir
    _, args = _parse(["train", "--config", "synthetic_study"])  # the old spelling still works
    assert train.validate(args)[1] == "runs/synthetic_study"
    _, args = _parse(["train", "--preset", "synthetic_study", "--workdir", "elsewhere"])
    assert train.validate(args)[1] == "elsewhere"
    # the work directory a command reads: --ckpt everywhere, --workdir (train's name) as an alias
    for command in (["evaluate"], ["predict", "--out", "o"], ["parity", "--reference", "r.npz"]):
        assert _parse([*command, "--workdir", "W"])[1].ckpt == "W"
        assert _parse([*command, "--ckpt", "W"])[1].ckpt == "W"


def test_dataset_layout_warnings_name_count_and_first_file(tmp_path, capsys):
    tree = _tree(tmp_path / "tree", frames=(("00", "000000"), ("00", "000005"), ("00", "000010"), ("08", "000000")))
    seq = tree / "sequences" / "00"
    (seq / "velodyne" / "000005.bin").write_bytes(b"")
    (seq / "velodyne" / "000010.bin").write_bytes(b"")
    with open(seq / "voxels" / "000010.bin", "r+b") as f:
        f.truncate(100)
    train, args = _parse(["train", "--data", str(tree)])
    cfg, _ = train.validate(args)
    assert cfg.data.root == str(tree)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("voxdet-jax train: warning: 2 empty velodyne scan(s)")
    assert str(seq / "velodyne" / "000005.bin") in lines[0]
    assert lines[1].startswith("voxdet-jax train: warning: 1 voxels/*.bin file(s)") and "does not read it" in lines[1]
    assert str(seq / "voxels" / "000010.bin") in lines[1]
    # a clean tree: no warning
    train.validate(_parse(["train", "--data", str(_tree(tmp_path / "clean"))])[1])
    assert capsys.readouterr().err == ""
    # a truncated velodyne scan or a missing .invalid is an error (reading them would fail mid-training)
    (seq / "velodyne" / "000000.bin").write_bytes(b"\0" * 10)
    assert main(["train", "--data", str(tree)]) == 2
    assert "not a multiple of 16" in capsys.readouterr().err
    (seq / "velodyne" / "000000.bin").write_bytes(b"")
    (tree / "sequences" / "08" / "voxels" / "000000.invalid").unlink()
    assert main(["train", "--data", str(tree)]) == 2
    assert "000000.invalid' missing" in capsys.readouterr().err


def test_workdir_that_is_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("")
    assert main(["train", "--workdir", str(f)]) == 2
    assert (
        capsys.readouterr().err == f"voxdet-jax train: error: --workdir {str(f)!r}: expected a directory, got a file\n"
    )
    assert main(["train", "--workdir", str(f / "sub")]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------------
# the README's parity commands, the library log lines, and the config an export carries (converted fixture)


def _readme_parity_commands() -> list[list[str]]:
    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = text.split("The end-to-end comparison also runs through the CLI", 1)[1].split("```", 2)[1]
    cmds = [line.split() for line in block.strip().splitlines() if line.startswith("voxdet-jax ")]
    assert [c[1] for c in cmds] == ["convert", "parity"], cmds
    return [c[1:] for c in cmds]


@pytest.fixture(scope="module")
def readme_workdir(tmp_path_factory):
    """The README's two parity commands, as written, with fixture.npz / DIR filled in."""
    from conftest import load_fixture

    load_fixture("voxdet_lidar_e2e")  # skip (or fail in CI) without the fixtures
    from conftest import fixtures_dir

    fixture = str(fixtures_dir() / "voxdet_lidar_e2e.npz")
    out = tmp_path_factory.mktemp("readme") / "DIR"
    results = []
    for argv in _readme_parity_commands():
        argv = [fixture if a == "fixture.npz" else str(out) if a == "DIR" else a for a in argv]
        results.append(_cli(argv))
    return out, results


@pytest.mark.slow
def test_readme_parity_commands_work_as_written(readme_workdir):
    out, ((rc1, out1, err1, _), (rc2, out2, err2, _)) = readme_workdir
    assert rc1 == 0, err1
    assert json.loads(out1.strip().splitlines()[-1])["params"] == 421_076
    assert rc2 == 0, err2
    assert out2.strip().splitlines()[-1] == "parity: 3/3 within tolerance"
    for text in (err1, err2):
        assert "absl" not in text and "orbax" not in text.lower(), text


@pytest.mark.slow
def test_evaluate_prints_no_library_log_lines(readme_workdir, tmp_path):
    from voxdet_jax.data import semantickitti as sk

    out, _ = readme_workdir
    grid = (16, 16, 8)  # the fixture model's label grid (label_downsample 1)
    raw = np.zeros(grid, np.uint16)
    raw[..., :2] = 40
    raw[4:8, 4:8, 2:4] = 10
    seq = tmp_path / "tree" / "sequences" / "08"
    sk.write_label(seq / "voxels" / "000000.label", raw)
    sk.write_bitfile(seq / "voxels" / "000000.bin", (raw > 0).astype(np.uint8))
    sk.write_bitfile(seq / "voxels" / "000000.invalid", np.zeros(grid, np.uint8))
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([0, -25, -2], [51, 25, 4], (500, 3)), rng.uniform(0, 1, (500, 1))], 1)
    sk.write_points(seq / "velodyne" / "000000.bin", pts.astype(np.float32))
    rc, stdout, err, _ = _cli(["evaluate", "--ckpt", str(out), "--data", str(tmp_path / "tree"), "--json"])
    assert rc == 0, err
    assert "miou" in json.loads(stdout[stdout.index("{") :])
    for marker in ("absl", "CheckpointManagerOptions", "read only", "orbax"):
        assert marker not in err and marker not in stdout, (marker, err)


@pytest.mark.slow
def test_export_carries_its_config_and_verbose_shows_library_lines(readme_workdir, tmp_path):
    out, _ = readme_workdir
    export = tmp_path / "export.safetensors"
    rc, _, err, _ = _cli(["convert", "--to-torch", str(out), "--out", str(export), "--verbose"])
    assert rc == 0, err
    assert "CheckpointManagerOptions.read_only=True" in err  # --verbose shows what is hidden by default
    from voxdet_jax.porting.checkpoints import read_export_config

    carried = read_export_config(export)
    assert carried == json.loads((out / "config.json").read_text())
    back = tmp_path / "back"
    rc, stdout, err, _ = _cli(["convert", "--from-torch", str(export), "--out", str(back)])  # no --preset needed
    assert rc == 0, err
    assert json.loads(stdout.strip().splitlines()[-1])["params"] == 421_076
    assert json.loads((back / "config.json").read_text())["model"] == carried["model"]
    assert "absl" not in err


def test_missing_aux_head_keys_get_a_hint(tmp_path, capsys):
    from conftest import fixtures_dir, load_fixture

    from voxdet_jax.porting.checkpoints import write_state_dict
    from voxdet_jax.porting.torch_state import state_dict_from_fixture

    sd = state_dict_from_fixture(load_fixture("voxdet_lidar_e2e"))
    no_aux = write_state_dict({k: v for k, v in sd.items() if not k.startswith("pts_bbox_head_aux.")},
                              tmp_path / "no_aux.npz")  # fmt: skip
    ref = str(fixtures_dir() / "voxdet_lidar_e2e.npz")
    assert main(["convert", "--from-torch", str(no_aux), "--official-config", ref, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "missing keys" in err and "it has no auxiliary OccHead keys" in err and "--set aux_head=false" in err
    # the wrong preset: the hint names the presets whose head the checkpoint matches
    ckpt = write_state_dict(sd, tmp_path / "sd.npz")
    assert main(["convert", "--from-torch", str(ckpt), "--preset", "tiny_synthetic", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "hint: its head has 20 classes x 8 channels (model.head_channels=8), like preset synthetic_study," in err
    assert "it has the auxiliary OccHead (pts_bbox_head_aux.*): add --set aux_head=true" in err
    assert not (tmp_path / "o").exists()
    # without --preset / --official-config a plain state dict is refused with what to give
    assert main(["convert", "--from-torch", str(no_aux), "--out", str(tmp_path / "o")]) == 2
    assert "needs --preset NAME or --official-config FILE" in capsys.readouterr().err


def test_convert_rejects_bad_outputs_before_jax(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    src = tmp_path / "sd.npz"
    np.savez(src, a=np.zeros(1))
    rc, _, err, _ = _cli(["convert", "--from-torch", str(src), "--preset", "tiny_synthetic", "--out",
                          str(tmp_path / "full")])  # fmt: skip
    assert rc == 2 and "already exists and is not empty (--overwrite replaces it)" in err
    assert os.listdir(tmp_path / "full") == ["x"]
