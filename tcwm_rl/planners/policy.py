"""Acting from the policy prior alone: the world model's policy head, no search (TD-MPC's
planning-budget baseline; TD-MPC2's ``act`` without ``mpc``)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from tcwm_rl.models.world_model import LatentWorldModel


class PolicyPriorActor(TensorDictModuleBase):
    """``action = pi(encoder(obs))``: a collector policy that plans nothing.

    Reads the encoder's observation key(s); writes ``action``. While collecting (TorchRL's
    exploration type RANDOM or unset) it acts with the policy's sample, when evaluating
    (DETERMINISTIC / MODE / MEAN) with its mean, as TD-MPC2's ``act(mpc=False)`` does
    (``pi(z)[int(not eval_mode)]``). Has the planner's ``reset`` (nothing to forget), so the
    loops take it in a ``LatentMPC``'s place.

    Args:
        world_model: has an encoder and a policy.

    Raises:
        ValueError: if the world model has no policy.
    """

    def __init__(self, world_model: LatentWorldModel) -> None:
        super().__init__()
        if world_model.policy is None:
            raise ValueError("PolicyPriorActor needs a world model with a policy.")
        self.world_model = world_model
        self.in_keys = list(world_model.encoder.in_keys)
        self.out_keys = ["action"]

    def reset(self) -> None:
        """Nothing to forget: the policy acts on the current observation alone."""

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        wm, mode = self.world_model, self.world_model.training
        wm.eval()
        try:
            flat = td.reshape(-1) if td.batch_dims else td.unsqueeze(0)
            latent = wm.encode_obs(*[flat.get(k) for k in self.in_keys])
            explore = exploration_type() in (None, ExplorationType.RANDOM)
            action = wm.policy_action(latent, deterministic=not explore)
        finally:
            wm.train(mode)
        td.set("action", action.reshape(*td.batch_size, action.shape[-1]))
        return td
