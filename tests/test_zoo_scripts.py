"""The zoo scripts through the bridge: record_video, record_training, push_to_hub and load_from_hub, offline."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_zoo import RUN_DIR, TINY, TMAZE

from sb3_memo import MemoPPO, zoo

MODEL_NAME = "memo_ppo-sb3_memo-TMaze50-v0"  # the hub's name: {algo}-{env id with "/" -> "-"}
VIDEO_STEPS = 60


def run_zoo(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sb3_memo.zoo", *args], cwd=cwd, capture_output=True, text=True, timeout=180, check=False
    )


def count_frames(path: Path) -> int:
    import imageio.v2 as imageio

    with imageio.get_reader(path) as reader:
        return reader.count_frames()


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A folder with ``logs/memo_ppo/<run>/``: a final and a best model, trained for a few hundred steps."""
    folder = tmp_path_factory.mktemp("zoo_scripts")
    train = run_zoo(
        "train",
        *("--algo", "memo_ppo", "--env", TMAZE, "-n", "256", "--seed", "1", "--eval-freq", "128", "--eval-episodes", "1"),
        *("--num-threads", "1", "-params", *TINY),
        cwd=folder,
    )
    assert train.returncode == 0, train.stderr[-2000:]
    return folder


@pytest.fixture(scope="module")
def pushed(trained, tmp_path_factory) -> tuple[Path, list[tuple[str, dict]]]:
    """``push_to_hub`` run with the hub calls mocked: the repo folder it prepared, and the calls."""
    from huggingface_hub import HfApi

    folder = tmp_path_factory.mktemp("hub")
    calls: list[tuple[str, dict]] = []

    def snapshot_download(self, repo_id: str, local_dir: Path, **kwargs) -> str:
        calls.append(("snapshot_download", dict(repo_id=repo_id, **kwargs)))
        Path(local_dir).mkdir(parents=True, exist_ok=True)  # a new, empty repo
        return str(local_dir)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(HfApi, "create_repo", lambda self, **kwargs: calls.append(("create_repo", kwargs)) or "mocked")
        patch.setattr(HfApi, "snapshot_download", snapshot_download)
        patch.setattr(HfApi, "upload_folder", lambda self, **kwargs: calls.append(("upload_folder", kwargs)))
        patch.chdir(folder)
        patch.setattr(sys, "argv", ["zoo"])
        logs = str(trained / "logs")
        zoo.main(["push_to_hub", "--algo", "memo_ppo", "--env", TMAZE, "-f", logs, "-orga", "me", "-n", str(VIDEO_STEPS)])
    return folder / "hub" / MODEL_NAME, calls


def test_record_video_records_a_memo_model(trained, tmp_path, monkeypatch):
    monkeypatch.chdir(trained)
    monkeypatch.setattr(sys, "argv", ["zoo"])
    zoo.main(["record_video", "--algo", "memo_ppo", "--env", TMAZE, "-f", "logs", "-n", str(VIDEO_STEPS), "-o", str(tmp_path)])
    (video,) = tmp_path.glob(f"final-model-{MODEL_NAME}-step-0-to-step-{VIDEO_STEPS}.mp4")
    assert count_frames(video) == VIDEO_STEPS


def test_record_training_records_every_model_through_the_bridge(trained, tmp_path):
    # rl-zoo3's record_training spawns `python -m rl_zoo3.record_video`, which rejects memo_ppo
    videos = tmp_path / "videos"
    result = run_zoo(
        "record_training",
        *("--algo", "memo_ppo", "--env", TMAZE, "-f", "logs", "-n", str(VIDEO_STEPS), "-o", str(videos)),
        cwd=trained,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    for prefix in ("final-model", "best-model"):
        assert len(list(videos.glob(f"{prefix}-{MODEL_NAME}-*.mp4"))) == 1, prefix
    assert count_frames(videos / "training.mp4") == 2 * VIDEO_STEPS  # joined by ffmpeg, with their titles


def test_zoo_subprocesses_are_redirected_to_the_bridge_only_while_it_runs():
    original = subprocess.call
    with zoo._zoo_subprocesses_through_bridge():
        assert subprocess.call is not original
        assert zoo._through_bridge(["python", "-m", "rl_zoo3.record_video", "--algo", "memo_ppo"]) == [
            *(sys.executable, "-m", "sb3_memo.zoo", "record_video", "--algo", "memo_ppo")
        ]
        assert zoo._through_bridge(["ffmpeg", "-i", "x.mp4"]) == ["ffmpeg", "-i", "x.mp4"]
        assert zoo._through_bridge("python -m rl_zoo3.record_video") == "python -m rl_zoo3.record_video"
        assert subprocess.call([sys.executable, "-c", "raise SystemExit(3)"]) == 3
    assert subprocess.call is original


def test_ffmpeg_is_put_on_the_path_when_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no ffmpeg there
    with zoo._ffmpeg_on_path():
        ffmpeg = shutil.which("ffmpeg")
        assert ffmpeg is not None
        assert subprocess.run([ffmpeg, "-version"], capture_output=True, check=False).returncode == 0
    assert os.environ["PATH"] == str(tmp_path) and shutil.which("ffmpeg") is None


def test_generate_metadata_is_the_dict_rl_zoo3_expects():
    import importlib

    metadata = zoo.generate_metadata("MemoPPO", TMAZE, 0.5, 0.25)
    assert isinstance(metadata, dict)
    assert metadata["library_name"] == "stable-baselines3" and TMAZE in metadata["tags"]
    (result,) = metadata["model-index"][0]["results"]
    assert result["metrics"][0]["value"] == "0.50 +/- 0.25"
    hf_push = importlib.import_module("huggingface_sb3.push_to_hub")
    with zoo._hub_metadata_compat():
        from huggingface_sb3.push_to_hub import generate_metadata  # what rl_zoo3.push_to_hub imports

        assert generate_metadata is zoo.generate_metadata
    assert not hasattr(hf_push, "generate_metadata")  # only while the command runs


def test_push_to_hub_prepares_the_repo_folder_offline(pushed, trained):
    from huggingface_hub import metadata_load

    repo, calls = pushed
    assert [name for name, _ in calls] == ["create_repo", "snapshot_download", "upload_folder"]
    assert calls[0][1]["repo_id"] == f"me/{MODEL_NAME}"
    assert calls[-1][1]["folder_path"] == Path("hub") / MODEL_NAME
    metadata = metadata_load(repo / "README.md")
    assert TMAZE in metadata["tags"] and metadata["model-index"][0]["name"] == "MemoPPO"
    assert "python -m rl_zoo3.train --algo memo_ppo" in (repo / "README.md").read_text()
    run = trained / "logs" / "memo_ppo" / RUN_DIR / "sb3_memo-TMaze50-v0"
    assert (repo / "config.yml").read_text() == (run / "config.yml").read_text()
    assert json.loads((repo / "results.json").read_text())["n_eval_episodes"] == 10
    assert count_frames(repo / "replay.mp4") > 0  # re-encoded by the ffmpeg command
    model = MemoPPO.load(repo / f"{MODEL_NAME}.zip", device="cpu")
    assert model.policy.memory_config.l_seg == 8


def test_load_from_hub_lays_out_a_pushed_memo_model(pushed, tmp_path, monkeypatch):
    import huggingface_sb3
    from requests.exceptions import HTTPError

    repo, _ = pushed

    def load_from_hub(repo_id: str, filename: str) -> str:
        assert repo_id == f"me/{MODEL_NAME}"
        if not (repo / filename).is_file():
            raise HTTPError(f"404: {filename}")
        return str(repo / filename)

    monkeypatch.setattr(huggingface_sb3, "load_from_hub", load_from_hub)
    monkeypatch.setattr(sys, "argv", ["zoo"])
    zoo.main(["load_from_hub", "--algo", "memo_ppo", "--env", TMAZE, "-orga", "me", "-f", str(tmp_path / "logs")])
    run = tmp_path / "logs" / "memo_ppo" / RUN_DIR
    assert (run / "sb3_memo-TMaze50-v0" / "config.yml").read_text() == (repo / "config.yml").read_text()
    assert (run / "evaluations.npz").is_file()
    assert MemoPPO.load(run / "sb3_memo-TMaze50-v0.zip", device="cpu").policy.memory_config.l_seg == 8
    assert len(list(run.glob("*.monitor.csv"))) == 2  # the training envs' monitors, from train_eval_metrics.zip
