"""Hub sharing, offline: a fake of the Hub client (the ``HfApi`` methods LeRobot and we call) stores every
upload in a temporary Hub cache, so that pushed cards can be read back and ``from_pretrained`` resolves a repo
id to the pushed files (``HF_HUB_OFFLINE=1``: ``hf_hub_download`` reads the cache)."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import huggingface_hub
import numpy as np
import pytest
import torch
from huggingface_hub import HfApi
from huggingface_hub.utils import filter_repo_objects
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset
from lerobot_policy_iim.gcn.configuration_iim_gcn import IIMGcnConfig
from lerobot_policy_iim.gcn.modeling_iim_gcn import IIMGcnPolicy
from lerobot_policy_iim.iim.configuration_iim import IIMConfig
from lerobot_policy_iim.iim.modeling_iim import IIMPolicy, encode_part_config, load_part
from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig
from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig

from iim_lerobot import hub
from iim_lerobot.task.skeleton import NUM_KEYPOINTS

torch.set_num_threads(1)
SHA = "0123456789abcdef0123456789abcdef01234567"
DATASET_REPO = "tester/pbpose_tiny"
POLICY_REPO = "tester/iim_gcn_tiny"


class FakeHub:
    """The Hub as a folder in the Hub cache layout: ``<cache>/<type>s--<user>--<name>/snapshots/<SHA>/``."""

    def __init__(self, cache: Path) -> None:
        self.cache = cache
        self.calls: list[tuple[str, str, str | None]] = []  # (method, repo_id, path_in_repo or None)
        self.tags: dict[str, set[str]] = {}

    def folder(self, repo_id: str, repo_type: str | None = None) -> Path:
        storage = self.cache / f"{repo_type or 'model'}s--{repo_id.replace('/', '--')}"
        (storage / "refs").mkdir(parents=True, exist_ok=True)
        (storage / "refs" / "main").write_text(SHA)
        snap = storage / "snapshots" / SHA
        snap.mkdir(parents=True, exist_ok=True)
        return snap

    def readme(self, repo_id: str, repo_type: str | None = None) -> str:
        return (self.folder(repo_id, repo_type) / "README.md").read_text(encoding="utf-8")

    # --------------------------------------------------------------------------- HfApi methods
    def create_repo(self, _api: HfApi, repo_id: str, *, repo_type: str | None = None, **_: Any) -> Any:
        self.calls.append(("create_repo", repo_id, None))
        self.folder(repo_id, repo_type)
        return SimpleNamespace(repo_id=repo_id, url=f"https://huggingface.co/{repo_id}")

    def create_branch(self, _api: HfApi, repo_id: str, *, branch: str, **_: Any) -> None:
        self.calls.append(("create_branch", repo_id, branch))

    def upload_folder(
        self,
        _api: HfApi,
        *,
        repo_id: str,
        folder_path: str | Path,
        repo_type: str | None = None,
        allow_patterns: list[str] | str | None = None,
        ignore_patterns: list[str] | str | None = None,
        **_: Any,
    ) -> Any:
        root = Path(folder_path)
        files = [p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()]
        dest = self.folder(repo_id, repo_type)
        for rel in filter_repo_objects(files, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(root / rel, dest / rel)
            self.calls.append(("upload_folder", repo_id, rel))
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"), oid=SHA)

    def upload_file(
        self,
        _api: HfApi | None = None,
        *,
        path_or_fileobj: str | Path | bytes,
        path_in_repo: str,
        repo_id: str,
        repo_type: str | None = None,
        **_: Any,
    ) -> str:
        data = path_or_fileobj if isinstance(path_or_fileobj, bytes) else Path(path_or_fileobj).read_bytes()
        dest = self.folder(repo_id, repo_type) / path_in_repo
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(data)
        self.calls.append(("upload_file", repo_id, path_in_repo))
        return f"https://huggingface.co/{repo_id}/blob/main/{path_in_repo}"

    def delete_tag(self, _api: HfApi, repo_id: str, *, tag: str, **_: Any) -> None:
        self.tags.setdefault(repo_id, set()).discard(tag)
        self.calls.append(("delete_tag", repo_id, tag))

    def create_tag(self, _api: HfApi, repo_id: str, *, tag: str, **_: Any) -> None:
        self.tags.setdefault(repo_id, set()).add(tag)
        self.calls.append(("create_tag", repo_id, tag))


@pytest.fixture
def fake_hub(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> FakeHub:
    fake = FakeHub(tmp_path / "hub_cache")
    for name in ("create_repo", "create_branch", "upload_folder", "upload_file", "delete_tag", "create_tag"):
        method = getattr(fake, name)
        monkeypatch.setattr(HfApi, name, lambda api, *a, _m=method, **k: _m(api, *a, **k))
    # RepoCard.push_to_hub calls the module-level upload_file (bound to huggingface_hub's default HfApi)
    monkeypatch.setattr(huggingface_hub.repocard, "upload_file", lambda **k: fake.upload_file(None, **k))
    # RepoCard.push_to_hub first has the Hub validate the YAML (a POST); here the card must parse locally
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda card, repo_type=None: card.data)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(fake.cache))
    assert huggingface_hub.constants.HF_HUB_OFFLINE, "tests/conftest.py sets HF_HUB_OFFLINE=1"
    return fake


def tiny_dataset(root: Path, repo_id: str = DATASET_REPO) -> LeRobotDataset:
    features = {
        "observation.keypoints": {"dtype": "float32", "shape": (NUM_KEYPOINTS, 3), "names": None},
        "label.variant": {"dtype": "int64", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id, 1, features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for i in range(3):
        kp = rng.random((NUM_KEYPOINTS, 3)).astype(np.float32)
        ds.add_frame({"observation.keypoints": kp, "label.variant": np.array([i % 4]), "task": "detect"})
    ds.save_episode()
    ds.finalize()
    return ds


def card_meta(text: str) -> dict[str, Any]:
    meta, _ = hub.split_front_matter(text)
    return meta


# ------------------------------------------------------------------------------------------ datasets
@pytest.mark.parametrize("kind", sorted(hub.DATASET_CARDS))
def test_card_files_front_matter_is_what_the_push_writes(kind: str) -> None:
    source = hub.card_source(kind)
    assert source is not None, f"datasets/{hub.DATASET_CARDS[kind].source} missing"
    assert card_meta(source.read_text()) == hub.DATASET_CARDS[kind].front_matter()


def test_pbpose_push_uploads_our_card_and_round_trips(fake_hub: FakeHub, tmp_path: Path) -> None:
    ds = tiny_dataset(tmp_path / "pbpose")
    card = hub.push_dataset(ds, "pbpose")
    text = fake_hub.readme(DATASET_REPO, "dataset")
    assert text == str(card)
    meta = card_meta(text)
    assert meta["license"] == "apache-2.0"
    assert meta["task_categories"] == ["keypoint-detection"]
    assert {"LeRobot", "iim", "plastic-bag"} <= set(meta["tags"])
    assert meta["configs"] == [{"config_name": "default", "data_files": "data/*/*.parquet"}]
    assert hub.PAPER_TITLE in text and "CoRL" in text and "Gao" in text
    assert f"`iim_lerobot` {hub.project_version()}" in text
    assert "Apache-2.0" in text and "More Information Needed" not in text
    assert "| `observation.keypoints` | float32 | (19, 3) |" in text  # datasets/pbpose.md's feature table
    assert '"label.variant"' in text  # meta/info.json
    # our card is the last README written, and the version tag comes after it
    readme_writes = [i for i, c in enumerate(fake_hub.calls) if c[2] == "README.md"]
    tag = fake_hub.calls.index(("create_tag", DATASET_REPO, CODEBASE_VERSION))
    assert len(readme_writes) == 2 and readme_writes[-1] < tag  # LeRobot's template card, then ours
    assert fake_hub.tags[DATASET_REPO] == {CODEBASE_VERSION}
    pushed = fake_hub.folder(DATASET_REPO, "dataset")
    assert not any(p.startswith("images/") for _, _, p in fake_hub.calls if p)
    back = LeRobotDataset(DATASET_REPO, root=pushed)
    assert back.meta.total_frames == 3
    for i in range(3):
        torch.testing.assert_close(back[i]["observation.keypoints"], ds[i]["observation.keypoints"])


def test_make_pbpose_pushes_an_existing_dataset(fake_hub: FakeHub, tmp_path: Path) -> None:
    from iim_lerobot.cli import make_pbpose

    root = tmp_path / "pbpose"
    tiny_dataset(root)
    argv = ["--root", str(root), "--export-only", "--push-to-hub", "--repo-id", DATASET_REPO, "--quiet"]
    assert make_pbpose.main(argv) == 0
    assert card_meta(fake_hub.readme(DATASET_REPO, "dataset"))["task_categories"] == ["keypoint-detection"]


def test_push_dataset_uploads_a_recorded_dataset_with_our_card(fake_hub: FakeHub, tmp_path: Path) -> None:
    """What ``lerobot-record --dataset.push_to_hub=false`` left on disk goes up with the demos card."""
    from iim_lerobot.cli import push_dataset

    root = tmp_path / "recorded"
    tiny_dataset(root, "tester/iim_demos_white")
    argv = ["--root", str(root), "--repo-id", "tester/iim_demos_white", "--card", "iim_demos"]
    assert push_dataset.main(argv) == 0
    text = fake_hub.readme("tester/iim_demos_white", "dataset")
    assert card_meta(text)["task_categories"] == ["robotics"] and hub.PAPER_TITLE in text
    with pytest.raises(SystemExit, match="no meta/info.json"):
        push_dataset.main(["--root", str(tmp_path / "none"), "--repo-id", "tester/x", "--card", "iim_demos"])
    with pytest.raises(SystemExit, match="USER/NAME"):
        push_dataset.main(["--root", str(root), "--repo-id", "local/x", "--card", "iim_demos"])


def test_pushes_refuse_a_local_repo_id_before_any_work(tmp_path: Path) -> None:
    from lerobot_robot_dual_kinova import record_demos

    from iim_lerobot.cli import make_pbpose

    with pytest.raises(SystemExit, match="USER/NAME"):
        make_pbpose.main(["--root", str(tmp_path / "new"), "--push-to-hub"])
    assert not (tmp_path / "new").exists()
    with pytest.raises(SystemExit, match="USER/NAME"):
        record_demos.main(["--push-to-hub", "--root", str(tmp_path / "demos")])
    assert not (tmp_path / "demos").exists()


def test_demos_card_is_a_robotics_card(tmp_path: Path) -> None:
    ds = tiny_dataset(tmp_path / "demos", "tester/iim_demos_white")
    text = str(hub.dataset_card("iim_demos", ds.meta.info, ds.repo_id))
    meta = card_meta(text)
    assert meta["task_categories"] == ["robotics"] and "dual-kinova" in meta["tags"]
    assert meta["license"] == "apache-2.0" and hub.PAPER_TITLE in text
    assert "observation.environment_state" in text  # datasets/iim_demos.md's feature sections


# ------------------------------------------------------------------------------------------ policies
def tiny_gcn() -> IIMGcnPolicy:
    torch.manual_seed(0)
    return IIMGcnPolicy(IIMGcnConfig(hidden_dim=8, num_layers=1, device="cpu", repo_id=POLICY_REPO))


def push_gcn(policy: IIMGcnPolicy) -> None:
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="tester/iim_demos_white"), policy=policy.config)
    policy.push_model_to_hub(cfg)


def assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k])


def test_policy_push_writes_our_card_and_round_trips(fake_hub: FakeHub) -> None:
    policy = tiny_gcn()
    push_gcn(policy)
    text = fake_hub.readme(POLICY_REPO)
    meta = card_meta(text)
    assert meta["license"] == "apache-2.0" and meta["library_name"] == "lerobot"
    assert {"iim_gcn", "iim", "plastic-bag", "lerobot", "robotics"} <= set(meta["tags"])
    assert meta["datasets"] == ["tester/iim_demos_white"] or meta["datasets"] == "tester/iim_demos_white"
    assert "pip install lerobot_policy_iim" in text
    assert f"lerobot-eval --policy.type=iim --policy.gcn_path={POLICY_REPO}" in text
    assert "from lerobot_policy_iim.gcn.modeling_iim_gcn import IIMGcnPolicy" in text
    assert f'IIMGcnPolicy.from_pretrained("{POLICY_REPO}")' in text
    assert hub.PAPER_TITLE in text and "Apache-2.0" in text
    assert "Model type not recognized" not in text
    pushed = fake_hub.folder(POLICY_REPO)
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= {
        p.name for p in pushed.iterdir()
    }
    assert_same_weights(IIMGcnPolicy.from_pretrained(pushed), policy)  # the folder
    assert_same_weights(IIMGcnPolicy.from_pretrained(POLICY_REPO), policy)  # the repo id, from the cache


def test_whole_policy_card_loads_with_policy_path() -> None:
    from lerobot_policy_iim.hub import model_card

    text = str(model_card(IIMPolicy, "iim", "tester/iim_bundle", None, None, []))
    assert "lerobot-eval --policy.path=tester/iim_bundle --env.type=plastic_bag" in text
    assert 'IIMPolicy.from_pretrained("tester/iim_bundle")' in text


# ------------------------------------------------------------------------------------------ iim parts
def test_iim_parts_load_from_a_hub_repo_id(fake_hub: FakeHub) -> None:
    gcn = tiny_gcn()
    push_gcn(gcn)
    assert_same_weights(load_part("gcn", POLICY_REPO, "iim_gcn"), gcn)
    parts = {
        "keypoint": IIMKeypointConfig(input_size=(48, 64), head_channels=16, flow_layers=2, flow_hidden=16),
        "sam": IIMSamConfig(channels=4, num_blocks=1),
        "primitive": IIMPrimitiveConfig(channels=(4, 4, 4, 4), hidden_dim=8),
    }
    cfg = IIMConfig(
        baseline="iim",
        parts={k: encode_part_config(v) for k, v in parts.items()},
        gcn_path=POLICY_REPO,
        depth_source="fixed",
    )
    assert_same_weights(IIMPolicy(cfg).parts["gcn"], gcn)


def test_iim_part_path_errors_name_the_path(fake_hub: FakeHub, tmp_path: Path) -> None:
    missing = str(tmp_path / "no_such_checkpoint")
    with pytest.raises(FileNotFoundError, match=r"gcn_path=.*no_such_checkpoint.* is no folder") as e:
        load_part("gcn", missing, "iim_gcn")
    assert "\n" not in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no config.json"):
        load_part("gcn", str(tmp_path / "empty"), "iim_gcn")
    with pytest.raises(FileNotFoundError, match=r"gcn_path='tester/never_pushed'.*Hub repo") as e:
        load_part("gcn", "tester/never_pushed", "iim_gcn")
    assert "\n" not in str(e.value)
