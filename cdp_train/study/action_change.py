"""How much zeroing one input of a trained policy changes the actions it predicts: the input ablations' probe
of whether a policy reads that input at all."""

from __future__ import annotations

from pathlib import Path


def action_change_when_zeroed(checkpoint: Path, dataset: Path, zeroed: str, windows: int = 256) -> dict:
    """How much zeroing an input ("force": the wrench; "tactile": o(t) - o(0)) changes a policy's predicted
    actions on demo windows, with the same diffusion noise: mean |Δa| over the mean |a|, overall and in the
    contact phases."""
    import numpy as np
    import torch

    from cdp_data.dataset import WindowDataset
    from cdp_data.shards import TACTILE
    from cdp_train.checkpoint import load_policy
    from cdp_train.train import image_features

    policy = load_policy(checkpoint)
    data = WindowDataset(dataset, policy.config.n_obs_steps, policy.config.horizon,
                         image_features=image_features(policy.config))
    picks = np.random.default_rng(0).choice(len(data), size=min(windows, len(data)), replace=False)
    batch = torch.utils.data.default_collate([data[int(i)] for i in picks])
    contact = np.isin(data._phase[data.obs_index[picks, -1]], ["alignment", "insertion"])
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    if zeroed == "force":
        ablated = obs | {"observation.wrench": torch.zeros_like(obs["observation.wrench"])}
    else:  # every observed tactile frame replaced by the episode's first
        ablated = obs | {key: obs[f"{key}_reference"].unsqueeze(1).expand_as(obs[key]).clone() for key in TACTILE}
    actions = [policy.predict_action_chunk(o, generator=torch.Generator().manual_seed(0)) for o in (obs, ablated)]
    diff = (actions[0] - actions[1]).abs().mean(dim=(1, 2)).numpy()
    scale = float(actions[0].abs().mean())
    return {"relative_change": float(diff.mean() / scale), "relative_change_in_contact":
            float(diff[contact].mean() / scale) if contact.any() else None, "windows": int(len(picks))}
