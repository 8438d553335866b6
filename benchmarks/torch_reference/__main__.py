"""The equality check of the PyTorch reference against jaxfuse at a config's sizes.

    python benchmarks/torch_reference [--config configs/paper.py] [--segments 4]
        [--latency 0.085]
    (or, from benchmarks/: python -m torch_reference ...)
"""

import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1]
# Run as a folder, Python puts this package's own folder first on sys.path, where its
# modules would shadow top-level names (training, model): import it from benchmarks/.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(BENCHMARKS)
elif str(BENCHMARKS) not in sys.path:
    sys.path.insert(0, str(BENCHMARKS))

import common  # noqa: E402, F401  (puts the repository root on sys.path)
import jax  # noqa: E402
import torch  # noqa: E402
from absl import flags  # noqa: E402

import torch_reference as tr  # noqa: E402
from jaxfuse import cli, nets  # noqa: E402

_LATENCY = flags.DEFINE_float(
    "latency", tr.LATENCY, "fix latency of the check's inputs, s (0.5 to 1.5 times it)")
cli.uses(cli.CONFIG, cli.SEGMENTS)


def main(argv):
    """The equality checks at ``--config``'s sizes (default configs/paper.py), the loss
    check on ``--segments`` (default 4) simulated segments."""
    del argv
    config = cli.config_or("paper")
    segments, latency = cli.value_or(cli.SEGMENTS, 4), _LATENCY.value
    model = nets.make_model(config.model)
    params = tr.perturbed_params(model)
    from jaxfuse.sim import datasets

    batch = datasets.generate_split(config.data, "train_short", 0, segments)
    name = flags.FLAGS["config"].config_filename if cli.CONFIG.value else "configs/paper.py"
    print(f"config {name}, latency {latency} s, torch {torch.__version__}, "
          f"jax {jax.__version__}")
    print("outputs and final carries, 20 cycles of 20 predictions (missing epochs, fixes "
          "without geometry, NaN components); recovery_*: 70 cycles started 150 m and 0.6 rad "
          "off consistent fixes, gains refusing them, until the recovery rule resets x, y "
          "and psi (streaming filters swap carries after 23 cycles):")
    print(tr.format_report(tr.check_equality(model, params, latency=latency)))
    print(f"loss and gradient, {segments} simulated 5 s segments (not augmented):")
    print(tr.format_report(tr.check_loss_equality(model, params, config.loss, batch)))


if __name__ == "__main__":
    cli.run(main)
