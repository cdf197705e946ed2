"""Run by LeRobot's python (tests/test_lerobot_plugins.py): LeRobot's own reader and our saved
processors give the adapter its training batch; prints the tactile windows as JSON.

    python plugin_windows.py CHECKPOINT DATASET INDEX...
"""

import json
import sys

from lerobot.configs import PreTrainedConfig
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.import_utils import register_third_party_plugins
from torch.utils.data import default_collate

register_third_party_plugins()
ckpt, root, *picks = sys.argv[1:]
cfg = PreTrainedConfig.from_pretrained(ckpt)
cfg.pretrained_path = ckpt
meta = LeRobotDatasetMetadata("local/plugin", root=root)
ds = LeRobotDataset("local/plugin", root=root, video_backend="pyav",
                    delta_timestamps=resolve_delta_timestamps(cfg, meta))
pre, _ = make_pre_post_processors(cfg, pretrained_path=ckpt)
policy = get_policy_class(cfg.type).from_pretrained(ckpt, config=cfg)
raw = default_collate([ds[int(i)] for i in picks])
batch = pre(raw)  # the processors keep episode_index (the baselines' key), not frame_index
ours = policy.batches.training_batch(batch, policy.model.backbone)
policy.train()
loss, info = policy(batch)
print(json.dumps({
    "tactile": ours["tactile"].tolist(), "tactile_future": ours["tactile_future"].tolist(),
    "history_pad": ours["tactile_history_is_pad"].tolist(),
    "visual_future_latent": list(ours["visual_future_latent"].shape),
    "episode_index": batch["episode_index"].tolist(), "frame_index": raw["frame_index"].tolist(),
    "state_mean": float(ours["state"].abs().mean()), "loss": float(loss),
    "loss_tactile": info["loss_tactile"], "region_scale": policy.region_scale.tolist(),
    "raw_torso_max": float(batch["observation.tactile.torso"].max()),
}))
