"""The SAC-HJ learner: ``train(env, config) -> TrainedFilter``.

>>> from mjx_hj.envs.toy import DriftingBoat
>>> from mjx_hj.train import TrainConfig, train
>>> trained = train(DriftingBoat(), TrainConfig(task="toy", obs_mode="toy", num_envs=64))  # doctest: +SKIP
>>> trained.value(obs)  # doctest: +SKIP

Modules: ``config`` (hyperparameters), ``replay`` (device replay buffer), ``sac_hj``
(losses and update), ``loop`` (jitted epochs, populations, devices), ``checkpoint``,
``sweep`` (variants in one program) and ``cli`` (``mjx-hj train|sweep|bench learner``).
"""

from mjx_hj.train.config import TrainConfig
from mjx_hj.train.loop import train
from mjx_hj.trained import TrainedFilter, load

__all__ = ["TrainConfig", "TrainedFilter", "load", "train"]
