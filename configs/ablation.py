"""The generalization ablation: what the receiver mixture and the field masking each buy.

    python train.py --config configs/ablation.py:VARIANT --workdir workdir/ablation_VARIANT \\
        --noevaluate

VARIANT is one of

* ``no_mixture``: the paper's setting, one receiver (RTK with dual antenna) and one car in
  training, no masking of quality fields, no scaling of the fix errors;
* ``no_masking``: the receiver and vehicle mixture, no masking;
* ``mixture``: the mixture with masking (the default configuration's data and losses).

All three train on a quarter of the default budget (8 + 5 epochs), so they compare with
each other, not with the default model. Wild-fix injection stays on in all three (it is
not part of the mixture). FusionNet's encoder is leaky (``model.fusion_encoder_negative_slope``
0.01): with the default ReLU a quarter budget ended the masked mixture still on the
plateau where every fix gets one constant gain, so the table measured how soon each
variant left it rather than what it learned.
"""

from configs import default

VARIANTS = ("no_mixture", "no_masking", "mixture")


def get_config(variant: str = "mixture"):
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
    config = default.get_config()
    config.train.short_epochs = 8
    config.train.long_epochs = 5
    config.model.fusion_encoder_negative_slope = 0.01
    if variant in ("no_mixture", "no_masking"):
        config.augment.mask_prob = 0.0
        config.augment.all_absent_prob = 0.0
    if variant == "no_mixture":
        config.augment.error_scale = (1.0, 1.0)
        for split in ("train_short", "train_long"):
            mix = config.data[split].receiver_mix
            for name in mix.keys():
                mix[name] = 1.0 if name == "rtk_dual" else 0.0
            config.data[split].vehicle_variety = False
    return config
