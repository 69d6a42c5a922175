"""Networks: layers and agent-batched MLPs, policy distributions, value-decomposition mixers."""
