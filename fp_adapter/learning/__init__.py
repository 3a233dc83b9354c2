"""The learned policies (paper IV-B and the baselines): the local force policy's network, dataset,
training, checkpoints and real-time inference, the reference vision-only and force-aware global
policies, and closed-loop model selection."""
