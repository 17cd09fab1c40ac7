"""The learning layer: vector envs for SB3, batched evaluation, training runs, action heatmaps."""
