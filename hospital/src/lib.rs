//! MARLHospital simulator (`shared/design/hospital.md`, specification v1).
