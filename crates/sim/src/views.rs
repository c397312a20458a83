//! The rendered views of a planar task: each camera's current frame and the one before the last
//! step, with the scenes and cameras they were drawn from. Observations, instance ids and exact
//! optical flow all come from here, so PushT and pick-and-place record them the same way.

use crate::pusht::render::{self, Camera, Frame, Scene};
use manirep_data::Image;
use manirep_data::keys::CameraArray;
use manirep_data::store::{ArrayData, Values};

/// Current and previous frames of `N` square cameras.
pub struct Views<const N: usize> {
    frames: [Frame; N],
    prev_frames: [Frame; N],
    scene: Scene,
    prev_scene: Scene,
    cams: [Camera; N],
    prev_cams: [Camera; N],
}

impl<const N: usize> Views<N> {
    /// Blank views of `size` x `size` pixels (call [`Views::reset`] before reading them).
    pub fn new(size: usize, floor: [u8; 3]) -> Self {
        let blank = || std::array::from_fn(|_| Frame::new(size, size));
        let empty = Scene {
            floor,
            items: Vec::new(),
            light: None,
            intensity: 1.0,
        };
        let cam = Camera::top(size, size);
        Self {
            frames: blank(),
            prev_frames: blank(),
            scene: empty.clone(),
            prev_scene: empty,
            cams: [cam; N],
            prev_cams: [cam; N],
        }
    }

    /// Draw the first frame of an episode; the frame "before" it is the same one, so the flow
    /// of the first frame is zero.
    pub fn reset(&mut self, scene: Scene, cams: [Camera; N]) {
        self.draw(scene, cams);
        self.prev_scene = self.scene.clone();
        self.prev_cams = self.cams;
        self.prev_frames = self.frames.clone();
    }

    /// Draw the frame after a step; the current frame becomes the previous one.
    pub fn advance(&mut self, scene: Scene, cams: [Camera; N]) {
        std::mem::swap(&mut self.frames, &mut self.prev_frames);
        std::mem::swap(&mut self.scene, &mut self.prev_scene);
        self.prev_cams = self.cams;
        self.draw(scene, cams);
    }

    fn draw(&mut self, scene: Scene, cams: [Camera; N]) {
        self.scene = scene;
        self.cams = cams;
        for (frame, cam) in self.frames.iter_mut().zip(&self.cams) {
            render::render_into(&self.scene, cam, frame);
        }
    }

    /// Current frames (RGB and instance ids), in camera order.
    pub fn frames(&self) -> &[Frame; N] {
        &self.frames
    }

    /// Cameras of the current frames.
    pub fn cameras(&self) -> &[Camera; N] {
        &self.cams
    }

    /// Scene of the current frames.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The current RGB images, in camera order.
    pub fn images(&self) -> Vec<Image> {
        self.frames.iter().map(|f| f.rgb.clone()).collect()
    }

    /// Exact optical flow of the last step for camera `cam`: H*W*2 pixel displacements from
    /// the frame before the step to the frame after it.
    pub fn flow(&self, cam: usize) -> Vec<f32> {
        render::flow(
            &self.prev_scene,
            &self.scene,
            &self.prev_cams[cam],
            &self.cams[cam],
            &self.prev_frames[cam].ids,
        )
    }

    /// `ids_<camera>` of the current frames, for `names` in camera order.
    pub fn id_arrays(&self, names: &[String]) -> Vec<(String, ArrayData)> {
        names
            .iter()
            .zip(&self.frames)
            .map(|(cam, f)| {
                let (h, w) = (f.rgb.height, f.rgb.width);
                (
                    CameraArray::Ids.key(cam),
                    ArrayData::new(vec![h, w], Values::U8(f.ids.clone())),
                )
            })
            .collect()
    }

    /// `flow_<camera>` of the last step, for `names` in camera order.
    pub fn flow_arrays(&self, names: &[String]) -> Vec<(String, ArrayData)> {
        names
            .iter()
            .enumerate()
            .map(|(c, cam)| {
                let f = &self.frames[c];
                let (h, w) = (f.rgb.height, f.rgb.width);
                (
                    CameraArray::Flow.key(cam),
                    ArrayData::new(vec![h, w, 2], Values::F32(self.flow(c))),
                )
            })
            .collect()
    }
}

/// The store's description of a fixed top camera over the whole arena and of a wrist camera
/// `wrist_span` units across that follows the agent, both `size` x `size`.
pub fn describe_top_and_wrist(size: usize, wrist_span: f64) -> serde_json::Value {
    let top = Camera::top(size, size);
    serde_json::json!({
        "top": { "width": size, "height": size, "span": top.span, "center": top.center,
                 "follows": null, "world_to_pixel": top.matrix() },
        "wrist": { "width": size, "height": size, "span": wrist_span, "center": null,
                   "follows": "agent", "world_to_pixel": null },
    })
}

/// An f32 array of `shape` from f64 values.
pub fn f32_array(shape: Vec<usize>, v: impl IntoIterator<Item = f64>) -> ArrayData {
    ArrayData::new(
        shape,
        Values::F32(v.into_iter().map(|x| x as f32).collect()),
    )
}
