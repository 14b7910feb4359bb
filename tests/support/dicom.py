"""A CT volume written as a DICOM series with SimpleITK, for the DICOM reader's tests and the bad-input
catalogue."""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk  # noqa: N813


def write_dicom_series(folder, hu, *, spacing=(0.8, 0.8, 2.5), slope=2.0, intercept=-1024.0,
                       series_uid="1.2.826.0.1.3680043.2.1125.1", skip=()):
    """Write ``hu`` (i, j, k) as a DICOM CT series with rescale slope/intercept tags.

    ITK's GDCM writer takes real-world values and stores ``(hu - intercept) / slope`` when the rescale
    tags are set (tests/landmarks/test_io.py reads the raw stored values back to prove it).
    """
    folder.mkdir(parents=True, exist_ok=True)
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(hu.shape[2]):
        if k in skip:
            continue
        sl = sitk.GetImageFromArray(hu[:, :, k].T[None, ...].astype(np.int16).copy())  # (1, rows=j, cols=i)
        sl.SetSpacing(spacing)
        origin_lps = (-10.0, -20.0, 30.0 + k * spacing[2])
        sl.SetOrigin(origin_lps)
        for tag, value in {
            "0008|0060": "CT",
            "0020|000d": "1.2.826.0.1.3680043.2.1125.9",
            "0020|000e": series_uid,
            "0020|0032": "\\".join(f"{v:.4f}" for v in origin_lps),
            "0020|0037": "1\\0\\0\\0\\1\\0",
            "0020|0013": str(k + 1),
            "0018|0050": f"{spacing[2]:.4f}",
            "0028|1052": f"{intercept:g}",
            "0028|1053": f"{slope:g}",
            "0008|0018": f"{series_uid}.{k + 1}",
        }.items():
            sl.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice_{series_uid[-3:]}_{k:03d}.dcm"))
        writer.Execute(sl)
    return folder
