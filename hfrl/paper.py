"""The paper's reported numbers (Tables 2, 3, 5), for side-by-side tables in the notebooks.

Transcribed from ../shared/paper/hyperfastrl.tex (Table 2 "gs_ablation_summary", Table 3
"gs_runtime_compare", Table 5 "param_counts"); runtimes are H100 wall-clock (Table 3: summed over 5 seeds).
"""

#: Table 2 — MLP encoder, GS ablation, 7.5M env steps:
#: GS → (runtime, final train, ±σ, final eval, ±σ, test min, test max, test σ)
TABLE2 = {
    1: ("29m 32s", -7.32, 0.30, -7.12, 2.87, -6.04, -2.25, 1.28),
    2: ("39m 11s", -5.61, 0.04, -5.50, 2.57, -2.80, -1.55, 0.43),
    3: ("55m 05s", -5.38, 0.08, -5.41, 2.50, -3.78, -1.59, 0.69),
    4: ("1h 02m", -5.20, 0.06, -5.10, 2.49, -2.38, -1.31, 0.38),
    6: ("1h 28m", -5.11, 0.07, -5.17, 2.46, -2.28, -1.28, 0.30),
    8: ("1h 49m", -5.18, 0.07, -5.36, 2.48, -3.20, -1.55, 0.50),
}

#: Table 3 — (encoder, GS) → (time over 5 seeds, final train, ±σ, final eval, ±σ, test min, test max, test σ)
TABLE3 = {
    ("mlp", 2): ("3h 17m", -5.42, 0.14, -5.36, 0.10, -2.80, -1.16, 0.42),
    ("mlp", 4): ("5h 21m", -5.20, 0.15, -5.13, 0.03, -2.38, -0.93, 0.37),
    ("fourier", 2): ("3h 24m", -5.39, 0.22, -5.37, 0.17, -7.15, -0.99, 0.91),
    ("fourier", 4): ("5h 21m", -5.42, 0.22, -5.36, 0.15, -9.33, -1.01, 1.19),
    ("kan", 2): ("4h 36m", -5.08, 0.05, -5.10, 0.12, -2.29, -0.89, 0.36),
    ("kan", 4): ("7h 56m", -5.08, 0.06, -5.04, 0.10, -2.23, -0.96, 0.32),
}

#: Table 5 — trainable / non-trainable parameters over the three hypernetworks
TABLE5 = {"mlp": (90_011_252, 0), "fourier": (90_404_468, 771), "kan": (95_975_322, 0)}
