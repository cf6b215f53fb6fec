python3 benchmarks/eval_throughput.py --batches 64 256 1024 2048 --configs small --batches 2048 --policy-batch 1024
