"""The train stage: the training loop, its data, the alignment losses and the trainer.

The networks it trains (backbones, heads, flow, checkpoints, the policy) live in
:mod:`wam4d.models`."""
