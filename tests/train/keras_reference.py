"""Slow references transcribed from Keras (no TensorFlow): ``apply_affine_transform`` and ``ReduceLROnPlateau``.

``keras_apply_affine_transform`` follows ``keras_preprocessing.image.affine_transformations.
apply_affine_transform`` (row_axis 0, col_axis 1, channel_axis 2, order 1): it builds the matrices
one by one and calls ``scipy.ndimage.affine_transform`` per channel, as Keras does.
``keras_plateau_lrs`` follows ``keras.callbacks.ReduceLROnPlateau.on_epoch_end`` (mode min, cooldown 0).
"""

from __future__ import annotations

import numpy as np


def keras_apply_affine_transform(x, theta=0, tx=0, ty=0, shear=0, zx=1, zy=1, fill_mode="nearest", cval=0.0):
    """Return ``x`` (float ``[H, W, C]``) transformed as Keras does (angles in degrees)."""
    from scipy import ndimage

    transform_matrix = None
    if theta != 0:
        theta = np.deg2rad(theta)
        transform_matrix = np.array([[np.cos(theta), -np.sin(theta), 0],
                                     [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    if tx != 0 or ty != 0:
        shift_matrix = np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]])
        transform_matrix = shift_matrix if transform_matrix is None else np.dot(transform_matrix, shift_matrix)
    if shear != 0:
        shear = np.deg2rad(shear)
        shear_matrix = np.array([[1, -np.sin(shear), 0], [0, np.cos(shear), 0], [0, 0, 1]])
        transform_matrix = shear_matrix if transform_matrix is None else np.dot(transform_matrix, shear_matrix)
    if zx != 1 or zy != 1:
        zoom_matrix = np.array([[zx, 0, 0], [0, zy, 0], [0, 0, 1]])
        transform_matrix = zoom_matrix if transform_matrix is None else np.dot(transform_matrix, zoom_matrix)
    if transform_matrix is None:
        return x
    h, w = x.shape[0], x.shape[1]
    o_x, o_y = float(h) / 2 + 0.5, float(w) / 2 + 0.5  # transform_matrix_offset_center(matrix, h, w)
    offset_matrix = np.array([[1, 0, o_x], [0, 1, o_y], [0, 0, 1]])
    reset_matrix = np.array([[1, 0, -o_x], [0, 1, -o_y], [0, 0, 1]])
    transform_matrix = np.dot(np.dot(offset_matrix, transform_matrix), reset_matrix)
    channels = np.rollaxis(x, 2, 0)
    out = [ndimage.affine_transform(c, transform_matrix[:2, :2], transform_matrix[:2, 2], order=1,
                                    mode=fill_mode, cval=cval) for c in channels]
    return np.rollaxis(np.stack(out, axis=0), 0, 3)


def keras_plateau_lrs(losses, lr, factor, patience, min_delta, min_lr):
    """Return the learning rate after each epoch's ``on_epoch_end(val_loss)`` (Keras' algorithm)."""
    best, wait, out = np.inf, 0, []
    for current in losses:
        if current < best - min_delta:
            best, wait = current, 0
        else:
            wait += 1
            if wait >= patience:
                if lr > min_lr:
                    lr = max(lr * factor, min_lr)
                wait = 0
        out.append(lr)
    return out
