//! LeRobot datasets in and out of manirep's episode store: format v3.0 read and written,
//! v2.1 / v2.0 read (a file per episode, episodes and tasks in JSON lines).
//!
//! A LeRobot v3 dataset is a directory:
//!
//! ```text
//! meta/info.json                           fps, features {key: {dtype, shape, names}}, path templates
//! meta/tasks.parquet                       task strings (the pandas index) and their task_index
//! meta/episodes/chunk-000/file-000.parquet one row per episode: length, frame range, files
//! data/chunk-000/file-000.parquet          one row per frame: numeric features, PNG images
//! videos/<key>/chunk-000/file-000.mp4      one camera's frames, episodes one after another
//! ```
//!
//! [`import()`] reads every episode into a new store (Parquet through the arrow crates, video
//! decoded by the `ffmpeg` program); [`export()`] writes a store as a dataset that
//! `lerobot.datasets.lerobot_dataset.LeRobotDataset` loads. Both build their output beside
//! the target (`<out>.partial`) and rename it into place when complete, so the target never
//! holds half a dataset.
//!
//! The files: `info` (meta/info.json, path templates), `names` (LeRobot feature names against
//! store keys), `table` (Parquet columns as frames of numbers or images), `video` (decoding
//! and encoding through ffmpeg), `import`, `export`, `stats` (meta/stats.json), `policy`
//! (a LeRobot Diffusion Policy as a manirep checkpoint, [`import_policy()`]) and
//! `diffusion_policy` (a checkpoint of Diffusion Policy's own training code, converted by
//! tools/convert_diffusion_policy.py, the same way, [`import_diffusion_policy()`]).

mod diffusion_policy;
mod export;
mod import;
mod info;
mod names;
mod policy;
mod stats;
mod table;
mod video;

pub use diffusion_policy::import_diffusion_policy;
pub use export::{ExportOptions, ExportSummary, ImageStorage, export};
pub use import::{ImportOptions, ImportSummary, import};
pub use info::{CODEBASE_VERSION, Feature, Info};
pub use names::{camera_of_feature, store_key_of_feature};
pub use policy::{PolicyImportSummary, import_policy};
pub use video::ffmpeg_program;
