"""``evaluate --gif``: the environment frame beside the top two information channels of the lattice."""

from __future__ import annotations

import os
from pathlib import Path

# frames are rendered off screen (rgb_array): without a display driver of its own, SDL prints
# "error: XDG_RUNTIME_DIR is invalid or not set", which reads like an ncactl error
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from ncactl.envs import scale_observation  # noqa: E402
from ncactl.evaluate import Condition, apply_condition  # noqa: E402
from ncactl.nca import NCA, run_env_step  # noqa: E402
from ncactl.pool import random_lattices  # noqa: E402
from ncactl.seeding import EpisodeStreams  # noqa: E402
from ncactl.specs import RunSpec  # noqa: E402

MAX_FRAMES = 300


@torch.no_grad()
def write_gif(spec: RunSpec, nca: NCA, path: Path, env_seed: int, max_steps: int,
              condition: Condition = Condition(), title: str = "") -> Path:
    """Play one greedy episode (at most MAX_FRAMES frames) and write it as a GIF.

    The episode's lattice and fire masks come from its env seed's own stream, as in
    ``evaluate.run_episodes``: the GIF shows the stored episode of that seed. Every frame carries
    ``title`` (the run), the step and the score so far; one colour bar serves both channels.
    """
    generator = EpisodeStreams([env_seed])
    env = gym.make(spec.env.id, max_episode_steps=max_steps, render_mode="rgb_array")
    obs, _ = env.reset(seed=env_seed)
    x = random_lattices(1, nca.spec, generator).unsqueeze(1)
    pictures, lattices, scores, score = [], [], [], 0.0
    for t in range(min(max_steps, MAX_FRAMES)):
        scaled = torch.from_numpy(scale_observation(spec.env.id, obs)).view(1, 1, -1)
        if condition.deleted_input is not None:
            scaled[..., condition.deleted_input] = 0.0
        x, q = run_env_step(nca.stacked(), x, scaled, nca, generator)
        x = apply_condition(x, condition, t, generator)
        pictures.append(env.render())
        lattices.append(x[0, 0, :-1].clone())
        obs, reward, terminated, truncated, _ = env.step(int(q[0, 0].argmax()))
        score += float(reward)
        scores.append(score)
        if terminated or truncated:
            break
    env.close()
    stack = torch.stack(lattices)  # [T, C-1, H, W]
    top = stack.var(dim=(0, 2, 3)).argsort(descending=True)[:2].tolist()
    limit = float(stack[:, top].abs().max()) or 1.0
    figure, axes = plt.subplots(1, 3, figsize=(9, 3.4), layout="constrained")
    image = axes[0].imshow(pictures[0])
    channels = [axes[i + 1].imshow(stack[0, c], cmap="RdBu", vmin=-limit, vmax=limit) for i, c in enumerate(top)]
    for i, c in enumerate(top):
        axes[i + 1].set_title(f"channel {c}")
    figure.colorbar(channels[0], ax=list(axes[1:]), shrink=0.8, label="cell value (both channels)")
    figure.suptitle(title)
    for axis in axes:
        axis.set_xticks([])
        axis.set_yticks([])

    def draw(frame: int):
        image.set_data(pictures[frame])
        for artist, c in zip(channels, top, strict=True):
            artist.set_data(stack[frame, c])
        axes[0].set_title(f"step {frame + 1}, score {scores[frame]:g}")
        return [image, *channels]

    animation = FuncAnimation(figure, draw, frames=len(pictures), blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    animation.save(path, writer=PillowWriter(fps=25))
    plt.close(figure)
    return path
