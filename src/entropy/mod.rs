//! Relative entropy, in nats: the KLD growth bound of the reference ([`bound`], the
//! paper's (34)-(35) and (50)-(51)), the Gaussian KLD of the Monte Carlo (surrogate
//! truth, [`gaussian`], (54)-(55)) with its sampling floor, and the non-Gaussian part
//! from particle clouds ([`knn`], beyond the paper) with its calibration table.
//!
//! Why the surrogate is only a surrogate: for a Gaussian reference pi_hat,
//! KL(pi || pi_hat) = KL(pi || N_pi) + KL(N_pi || pi_hat), with N_pi the Gaussian of
//! pi's mean and covariance. The Gaussian reduction of the paper's (54)-(55) is the
//! second term alone, a lower bound of the divergence; [`knn`] estimates the first.
pub mod bound;
pub mod gaussian;
pub mod knn;
pub mod knn_table;
pub mod neighbours;
pub mod scan;
pub mod special;
