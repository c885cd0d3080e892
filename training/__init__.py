"""Training N0-VTLA: samples and statistics (`data`), losses, stages and the loop (`train`), and
`TrainConfig` with the n0-train / n0-stats command lines (`cli`)."""
