"""One file per sampler; adding a sampler means adding a file here and nothing else."""
