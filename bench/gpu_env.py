"""bench/gpu.sh's env.json: the card, the driver, CUDA, torch and transformers, and the build record
of the gpu-bench binary (build.json beside it), with any library its loader cannot find.

usage: python bench/gpu_env.py GPU_BENCH_BINARY MODE CARD PEAK_TFLOPS
"""
import json, os, subprocess, sys
bin_, mode, card, peak = sys.argv[1:5]
def run(*cmd):
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=10).stdout.strip()
    except Exception as e:
        return f"unavailable: {e}"
info = {"stage": "env", "mode": mode, "card": card or None, "peak_bf16_tflops": float(peak) if peak else None,
        "nvidia_smi": run("nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm,power.limit",
                          "--format=csv"),
        "cuda_driver_version": run("nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"),
        "commit": run("git", "rev-parse", "HEAD") or None, "host_cpus": os.cpu_count(),
        "ld_library_path": os.environ.get("LD_LIBRARY_PATH", ""),
        "ldd_not_found": [l.strip() for l in run("ldd", bin_).splitlines() if "not found" in l]}
try:
    import torch, transformers
    info.update(torch=torch.__version__, torch_cuda=torch.version.cuda, transformers=transformers.__version__,
                cuda_available=torch.cuda.is_available())
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        info.update(device_name=p.name, capability=f"{p.major}.{p.minor}", memory_gib=p.total_memory / 2**30)
except Exception as e:
    info["python_error"] = str(e)
build = os.path.join(os.path.dirname(bin_), "build.json")
if os.path.exists(build):
    info["build"] = json.load(open(build))
print(json.dumps(info, indent=1))
