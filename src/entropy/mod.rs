//! Relative entropy (SPEC 6, 8, 13): the KLD growth bound of the reference, the
//! Gaussian KLD of the Monte Carlo (surrogate truth) with its sampling floor, and the
//! non-Gaussian part from particle clouds (k-NN) with its calibration table.
pub mod bound;
pub mod gaussian;
pub mod knn;
pub mod knn_table;
pub mod special;
