//! Learner library (to be written).
