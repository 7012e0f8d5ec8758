//! Models of the actuator: the KP hysteresis H, the plant G, and the mock rig.

pub mod hysteresis;
pub mod kp;
pub mod lti;
pub mod mock_rig;
pub mod plant;

pub use hysteresis::{HysteresisModel, ModelError, ModelRecord, ModelSource};
pub use kp::{KpHysteresis, KpOperator};
pub use mock_rig::MockRig;
pub use plant::{Plant, PlantModel};
