"""Moved (issue 18): the KITTI test splits are evaluated in fdn.evaluation.kitti_eigen, by ``fdn eval --kitti-split``."""

from fdn._moved import moved

__getattr__ = moved("fdn.kitti_eigen", "fdn.evaluation.kitti_eigen", "fdn eval --kitti-split SPLIT",
                    run=__name__ == "__main__")
