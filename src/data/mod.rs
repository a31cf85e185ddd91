//! Data sets: split files and the folder layouts of KITTI raw, KITTI odometry and Cityscapes.

pub mod kitti;
