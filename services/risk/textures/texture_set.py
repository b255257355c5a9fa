"""Y of the texture-switching scenario: N_TEXTURES mug textures, and the VAE latent that embeds them for the kNN graph.

Texture i is scikit-learn's digit image i (the thesis used 1,000 MNIST images), upscaled to the mug's
IMAGE_SIZE² texture and painted in two colours drawn from seed (TEXTURE_SEED, i), as the keypoint network's
training textures are (``common.objects.textures.digit_texture``). Its 8×8×3 thumbnail holds it exactly (the
upscaling repeats each pixel): the VAE (``services.risk.digits.models.Vae`` on 192 inputs) encodes that.

    kpam train texture-vae            # ~1 minute; writes weights/texture_vae.pt and its metrics
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from common.objects.textures import IMAGE_SIZE, N_DIGITS, digit_texture
from services.risk.digits.models import Vae

N_TEXTURES = N_DIGITS
TEXTURE_SEED = 81  # the colours' seed (sec. 8.1: Y is fixed data)
THUMBNAIL = 8  # [px] side of the exact thumbnail
LATENT = 8
WEIGHTS = Path(__file__).parent / "weights"
VAE_FILE, METRICS_FILE = "texture_vae.pt", "texture_vae.metrics.json"
HELD_OUT_EVERY = 5  # every fifth texture is held out of the VAE's fit, to score it


@lru_cache(maxsize=1)
def textures() -> np.ndarray:
    """(N_TEXTURES, IMAGE_SIZE, IMAGE_SIZE, 3) uint8: Y."""
    return np.stack([digit_texture(i, np.random.default_rng([TEXTURE_SEED, i])) for i in range(N_TEXTURES)])


def thumbnails(images: np.ndarray) -> np.ndarray:
    """(n, 3 THUMBNAIL²) float32 in [0, 1]: each texture's exact 8×8×3 thumbnail, flattened."""
    step = IMAGE_SIZE // THUMBNAIL
    return (images[:, ::step, ::step].reshape(len(images), -1) / 255.0).astype(np.float32)


def load_vae(directory: Path = WEIGHTS) -> Vae:
    path = directory / VAE_FILE
    if not path.exists():
        raise FileNotFoundError(f"no texture VAE at {path}: train it with `kpam train texture-vae`")
    vae = Vae(LATENT, n_inputs=3 * THUMBNAIL**2)
    vae.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return vae.eval()


def embedding(directory: Path = WEIGHTS) -> np.ndarray:
    """(N_TEXTURES, LATENT): the VAE's latent means of Y."""
    return embedding_of(load_vae(directory), torch.from_numpy(thumbnails(textures())))


def train(out: Path, epochs: int, seed: int, command: str) -> dict:
    """Fit the VAE on the textures not held out; write its weights and metrics (reconstruction BCE per split)."""
    from services.risk.digits.train import TrainConfig, fit_vae

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    started = time.perf_counter()
    data = torch.from_numpy(thumbnails(textures()))
    held = np.arange(N_TEXTURES) % HELD_OUT_EVERY == 0
    torch.manual_seed(seed)
    vae = Vae(LATENT, n_inputs=data.shape[1])
    losses = fit_vae(vae, data[~held], TrainConfig(seed=seed), epochs, torch.Generator().manual_seed(seed), progress=True)
    z = embedding_of(vae, data)
    metrics = {
        "command": command,
        "epochs": epochs, "seed": seed, "n_fit": int((~held).sum()), "n_held_out": int(held.sum()),
        "final_negative_elbo": losses[-1],
        "reconstruction_rmse_fit": _rmse(vae, data[~held]),
        "reconstruction_rmse_held_out": _rmse(vae, data[held]),
        "rmse_of_the_mean_texture": float((data - data.mean(0)).pow(2).mean().sqrt()),
        "latent_std": z.std(axis=0).round(3).tolist(),
        "train_seconds": time.perf_counter() - started,
    }
    out.mkdir(parents=True, exist_ok=True)
    torch.save(vae.state_dict(), out / VAE_FILE)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def embedding_of(vae: Vae, data: torch.Tensor) -> np.ndarray:
    """(n, LATENT) latent means of thumbnails ``data``."""
    with torch.inference_mode():
        return vae.eval().encode(data)[0].double().numpy()


def _rmse(vae: Vae, data: torch.Tensor) -> float:
    """Root-mean-square error [0-1 intensity] of decoding the latent means of ``data``."""
    with torch.inference_mode():
        return float((torch.sigmoid(vae.decode_logits(vae.encode(data)[0])) - data).pow(2).mean().sqrt())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="kpam train texture-vae", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=WEIGHTS, help="weights folder (default: the shipped one)")
    args = parser.parse_args(argv)
    command = " ".join(["kpam train texture-vae", *(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))])
    print(json.dumps(train(args.out, args.epochs, args.seed, command), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
