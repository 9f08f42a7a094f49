"""Stable-Baselines3 SAC training speed on HalfCheetah-v4, one torch thread (or THREADS).

Same network ([256, 256]), batch size (256), learning rate (1e-3), one gradient
update per env step as delayrl's default run; prints env steps/s over the steps after
the warm-up. Usage: sb3_speed.py [TOTAL_STEPS] [WARMUP] [THREADS]
"""
import json
import sys
import time
import warnings

warnings.filterwarnings("ignore")
import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

total = int(sys.argv[1]) if len(sys.argv) > 1 else 4000
warmup = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
threads = int(sys.argv[3]) if len(sys.argv) > 3 else 1
torch.set_num_threads(threads)


class Clock(BaseCallback):
    def __init__(self):
        super().__init__()
        self.start = None

    def _on_step(self):
        if self.num_timesteps == warmup:
            self.start = time.perf_counter()
        return True


clock = Clock()
model = SAC("MlpPolicy", gym.make("HalfCheetah-v4"), batch_size=256, learning_starts=warmup,
            learning_rate=1e-3, train_freq=1, gradient_steps=1,
            policy_kwargs=dict(net_arch=[256, 256]), device="cpu", seed=0, verbose=0)
model.learn(total_timesteps=total, callback=clock)
elapsed = time.perf_counter() - clock.start
print(json.dumps({"sb3_env_steps_per_s": (total - warmup) / elapsed, "steps": total - warmup, "threads": threads}))
