python3 benchmarks/train_throughput.py --experiments reflective_k8 --batch-sizes 32 --attention pallas
