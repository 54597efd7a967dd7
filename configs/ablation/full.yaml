# Ablation 'full': switches inputs, never the architecture; a switched-off input is replaced
# by a learned null embedding. Use with `+ablation=full`.
name: full
use_history: true
use_action: true
use_rgb: true
