"""Reports: what the project measures about the paper's denoiser, one command per report.

| module            | command                                  | what                                           |
|-------------------|------------------------------------------|------------------------------------------------|
| compare.py        | python -m reports.compare --mode=table   | noisy / KPCN / OIDN metrics per test frame     |
|                   | python -m reports.compare --mode=timing  | error against render + denoise time            |
| stability.py      | python -m reports.stability              | extreme HDR input through features and networks|
| plot_training.py  | python -m reports.plot_training          | loss and validation curves of a training run   |

Each command answers --help. The benchmarks (speed and memory) are in benchmarks/.
"""
