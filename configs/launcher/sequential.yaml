# The default: every cell in the experiment command's own process, one after another.
kind: sequential
