"""Run LCE's own interpreter on .tflite files (executed by the Python of a separate LCE venv, numpy < 2).

Usage: ``lce_predict.py INPUTS.npy OUT.npz MODEL.tflite...``: every model on every input row, batch 1, at
1 and 2 threads; saves ``<stem>_t<threads>`` arrays. LCE's package ``__init__`` imports TensorFlow for its
converter; the interpreter needs only its compiled extension, so the package is registered without it.
"""

import importlib
import importlib.util
import sys
from pathlib import Path

import numpy as np


def interpreter_class():
    spec = importlib.util.find_spec("larq_compute_engine")
    sys.modules["larq_compute_engine"] = importlib.util.module_from_spec(spec)
    return importlib.import_module("larq_compute_engine.tflite.python.interpreter").Interpreter


def main(argv):
    x = np.load(argv[0])
    Interpreter = interpreter_class()
    out = {}
    for model in argv[2:]:
        data = Path(model).read_bytes()
        for threads in (1, 2):
            it = Interpreter(data, num_threads=threads)
            out[f"{Path(model).stem}_t{threads}"] = np.stack([it.predict(x[i : i + 1])[0] for i in range(len(x))])
    np.savez(argv[1], **out)


if __name__ == "__main__":
    main(sys.argv[1:])
