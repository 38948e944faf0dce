"""Training-free VPR baselines of the paper's comparison (describers, see docs/ARCHITECTURE.md).

- :mod:`.hog`: OpenCV HOG, one window over the resized image, cosine matching (``HOG``: the paper's
  256x256 grayscale setup, 8100-D; ``HOG-vprbench``: VPR-Bench's 512x512 BGR setup, 35721-D).
- :mod:`.cohog`: CoHOG (Zaffar et al., RA-L 2020) as the authors' code runs it, with its own region matcher
  (``CoHOG``: ET 0.5; ``CoHOG-vprbench``: ET 0.4).

Each module's ``create(variant)`` returns a describer; :mod:`hbvpr.vpr.methods` imports them lazily.
The CNN references (VGG16, AlexNet, CALC) live in :mod:`hbvpr.models.references` (they need torch).
"""
