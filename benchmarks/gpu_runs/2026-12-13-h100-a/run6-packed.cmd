python3 benchmarks/packed_vs_separate.py --model small --ks 2 4 8 --batch 8 --write --attention pallas
