import numpy as np

from pipeline.synthetic.render import burn_label


def test_burn_label_writes_in_the_corner_only():
    img = np.zeros((240, 320, 3), np.uint8)
    burn_label(img)
    assert img[:40, :150].any() and not img[60:].any() and not img[:, 200:].any()
