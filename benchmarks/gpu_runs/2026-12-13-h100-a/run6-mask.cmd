python3 benchmarks/mask_kernels.py --ks 1,2,4,8,16 --head-dims 128,256 --no-tune --json /root/out/mask_kernels.json --results benchmarks/RESULTS.md 
