"""`lerobot-train ... --policy.push_to_hub=true --policy.repo_id=user/name`: what would reach the Hub.

The real `lerobot-train` runs in a subprocess with the Hub client cut at its network calls:
`HfApi.create_repo` and `HfApi.upload_folder` (the calls LeRobot 0.6.1 makes in
`PreTrainedPolicy.push_model_to_hub` and in the processors' `HubMixin.push_to_hub`). The stand-in
`upload_folder` copies the files the real one would send (its allow/ignore patterns applied), so the
test sees exactly the uploaded set: config, weights, train config, model card and both processors.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import tiny_policy_flags

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

REPO_ID = "someone/hdflow-point"

# Runs lerobot-train's own entry point with HfApi's two network calls replaced (no network is touched:
# every other HfApi method would fail under HF_HUB_OFFLINE=1).
HUB_STUB = r'''
import fnmatch, json, shutil, sys
from pathlib import Path
from types import SimpleNamespace
import huggingface_hub

capture = Path(sys.argv.pop(1))
calls = []

def create_repo(self, repo_id, **kwargs):
    calls.append({"call": "create_repo", "repo_id": repo_id, "private": kwargs.get("private")})
    return SimpleNamespace(repo_id=repo_id)

def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
    folder = Path(folder_path)
    dest = capture / f"upload_{len([c for c in calls if c['call'] == 'upload_folder'])}"
    files = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if allow_patterns and not any(fnmatch.fnmatch(rel, p) for p in allow_patterns):
            continue
        if ignore_patterns and any(fnmatch.fnmatch(rel, p) for p in ignore_patterns):
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, dest / rel)
        files.append(rel)
    calls.append({"call": "upload_folder", "repo_id": repo_id, "repo_type": kwargs.get("repo_type"),
                  "files": files, "dir": str(dest)})
    (capture / "calls.json").write_text(json.dumps(calls, indent=2))
    return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

huggingface_hub.HfApi.create_repo = create_repo
huggingface_hub.HfApi.upload_folder = upload_folder

from lerobot.scripts.lerobot_train import main
sys.argv[0] = "lerobot-train"
main()
'''


@pytest.fixture(scope="module")
def pushed(point_dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hub")
    stub, capture = tmp / "train_with_hub_stub.py", tmp / "captured"
    stub.write_text(HUB_STUB)
    capture.mkdir()
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    cmd = [sys.executable, str(stub), str(capture), "--policy.type=hdflow",
           f"--dataset.repo_id={point_dataset.repo_id}", f"--dataset.root={point_dataset.root}",
           f"--output_dir={tmp / 'train'}", "--policy.device=cpu", "--num_workers=0", "--batch_size=8",
           "--steps=4", "--save_freq=4", "--log_freq=2", "--policy.world_model_steps=2",
           "--policy.push_to_hub=true", f"--policy.repo_id={REPO_ID}", *tiny_policy_flags()]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    calls = json.loads((capture / "calls.json").read_text())
    return calls, output


def test_push_uploads_config_weights_processors_and_card(pushed):
    calls, output = pushed
    uploads = [c for c in calls if c["call"] == "upload_folder"]
    assert {c["repo_id"] for c in calls} == {REPO_ID}
    # One commit for the policy (push_model_to_hub), one per processor pipeline.
    assert len(uploads) == 3, calls
    policy_files = set(uploads[0]["files"])
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= policy_files
    processor_files = set(uploads[1]["files"]) | set(uploads[2]["files"])
    assert {"policy_preprocessor.json", "policy_postprocessor.json"} <= processor_files
    assert any(f.startswith("policy_preprocessor_step_") and f.endswith(".safetensors") for f in processor_files)
    assert any(f.startswith("policy_postprocessor_step_") and f.endswith(".safetensors") for f in processor_files)
    assert "README.md" not in processor_files  # a later commit must not replace the policy's model card
    assert f"Model pushed to https://huggingface.co/{REPO_ID}" in output

    policy_dir = Path(uploads[0]["dir"])
    config = json.loads((policy_dir / "config.json").read_text())
    assert config["type"] == "hdflow" and config["repo_id"] == REPO_ID and config["goal_tasks"]
    train_config = json.loads((policy_dir / "train_config.json").read_text())
    assert train_config["policy"]["type"] == "hdflow" and train_config["steps"] == 4


def test_uploaded_weights_load_as_an_hdflow_policy(pushed):
    """What `--policy.path=user/name` would download: the uploaded folders, merged, load back."""
    import shutil

    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    calls, _ = pushed
    uploads = [Path(c["dir"]) for c in calls if c["call"] == "upload_folder"]
    merged = uploads[0].parent / "merged"
    for folder in uploads:
        shutil.copytree(folder, merged, dirs_exist_ok=True)
    policy = HDFlowPolicy.from_pretrained(merged)
    assert int(policy.training_step) == 4

    from lerobot.processor import PolicyProcessorPipeline

    pre = PolicyProcessorPipeline.from_pretrained(merged, config_filename="policy_preprocessor.json")
    assert len(pre.steps) > 0


def test_model_card_describes_hdflow(pushed):
    calls, _ = pushed
    card = next(Path(c["dir"]) / "README.md" for c in calls if c["call"] == "upload_folder"
                and "README.md" in c["files"] and "model.safetensors" in c["files"])
    text = card.read_text()
    assert text.startswith("---\n")  # Hub metadata block
    header = text.split("---\n")[1]
    assert "hdflow" in header and "lerobot" in header  # tags / library
    for phrase in ("HDFlow", "world model", "subgoal", "energy", "manifold projection", "inverse dynamics",
                   REPO_ID, f"--policy.path={REPO_ID}"):
        assert phrase in text, phrase
