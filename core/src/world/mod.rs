//! The simulated cell the closed loop runs in, as data: the cell layout that also makes the
//! calibration file (`cell`), cloth meshes triangulated from the category templates (`mesh`),
//! the scene the MuJoCo world of `robots/world` loads (`scene`), and the ground truth of what
//! each prompt means on a frame of it (`labels`). The world itself runs beside the arms and
//! mirrors them from the command plane; nothing here steps physics.

pub mod cell;
pub mod labels;
pub mod mesh;
pub mod scene;

pub use cell::CellLayout;
pub use mesh::{ClothMesh, triangulate};
pub use scene::{BuiltScene, SceneOptions, WorldKeys, WorldScene};
