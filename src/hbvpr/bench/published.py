"""Published reference figures of Ferrarini et al., IROS 2022, for the study report -- published values only.

Every number here is quoted from the paper as reproduced in the project's issue texts (no number is
measured or derived here):

- first-stage parameters (32-bit / 1-bit) and MACs (millions, 32-bit / 1-bit): the paper's Table II;
- descriptor time per image on a Raspberry Pi 4 with LCE: HB12-FN 9.1 ms, FloppyNet 18.2 ms
  (i.e. HB12-FN takes 50% of FloppyNet's time);
- FloppyNet's first layer: 84% of its processing time (the paper's Fig. 7).

Entries a model does not have in those texts are simply absent (reports print "--").
"""

from __future__ import annotations

PUBLISHED_SOURCE = "Ferrarini et al., IROS 2022 (published values; Table II, Fig. 7, Raspberry Pi 4 + LCE)"

PUBLISHED: dict[str, dict[str, float]] = {
    "HB1-FN": {"params_32": 372, "params_1": 288, "macs_32_m": 1.1, "macs_1_m": 0.9},
    "HB4-FN": {"params_32": 1488, "params_1": 1152, "macs_32_m": 4.4, "macs_1_m": 3.5},
    "HB8-FN": {"params_32": 2976, "params_1": 2304, "macs_32_m": 8.8, "macs_1_m": 7.0},
    "HB12-FN": {"params_32": 4464, "params_1": 3456, "macs_32_m": 13.2, "macs_1_m": 10.5,
                "total_ms_rpi4": 9.1},
    "HB24-FN": {"params_32": 8928, "params_1": 6912, "macs_32_m": 26.4, "macs_1_m": 20.9},
    "HB48-FN": {"params_32": 17856, "params_1": 13824, "macs_32_m": 52.7, "macs_1_m": 41.8},
    "FloppyNet": {"params_32": 34848, "params_1": 0, "macs_32_m": 105.4, "macs_1_m": 0.0,
                  "total_ms_rpi4": 18.2, "first_stage_share": 0.84},
}

PUBLISHED_HB12_FLOPPYNET_RATIO = 0.5
"""HB12-FN / FloppyNet time on a Raspberry Pi 4 (9.1 ms / 18.2 ms), as the paper states."""
