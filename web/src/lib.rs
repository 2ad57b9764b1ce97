//! duet in a browser: text in, two persons' motion out, sampled on the page's WebGPU device with
//! the engine's WGSL. The text encoder runs on the CPU backend (one thread in wasm32); reading the
//! result back is the one await, on the browser's event loop. `web/main.js` drives it.

use std::path::Path;
use std::rc::Rc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Result};
use engine::Device;
use model::denoiser::{Arch, Denoiser};
use model::diffusion::{self, Diffusion, Sampler};
use model::motion::normalize::Norm;
use model::motion::{bvh, npy, skeleton, synth};
use model::sample::{self, Options, Wanted};
use model::text::TextEncoder;
use wasm_bindgen::prelude::*;

/// The loaded models; one sample at a time.
#[wasm_bindgen]
pub struct Duet {
    inner: Rc<Inner>,
}

struct Inner {
    dev: Device,
    model: Denoiser,
    norm: Norm,
    diff: Diffusion,
    encoder: TextEncoder,
    /// Steps the device has finished of the running sample, and its total.
    done: Arc<AtomicUsize>,
    total: AtomicUsize,
}

#[wasm_bindgen]
impl Duet {
    /// Opens the browser's WebGPU device and loads the denoiser (a model.safetensors) and the
    /// MiniLM text encoder's three files. Fails with a message starting "no WebGPU" when the
    /// browser offers no adapter.
    pub async fn open(model: Vec<u8>, tokenizer_json: String, encoder_config: String, encoder_weights: Vec<u8>) -> Result<Duet, JsError> {
        let dev = Device::gpu_async().await.map_err(|e| JsError::new(&format!("no WebGPU: this browser offers no usable WebGPU adapter ({e})")))?;
        let (model, norm, _) = sample::model_from_bytes(&dev, &model, "model.safetensors").map_err(js)?;
        if model.arch == Arch::Solo {
            return Err(JsError::new("model.safetensors is a `solo` model, which generates one person alone; the page shows interactions (use a twin model)"));
        }
        let encoder = TextEncoder::from_bytes(&encoder_weights, tokenizer_json.as_bytes(), encoder_config.as_bytes(), Path::new("minilm"), &Device::cpu()).map_err(|e| JsError::new(&e.to_string()))?;
        let diff = Diffusion::new(&dev);
        Ok(Duet { inner: Rc::new(Inner { dev, model, norm, diff, encoder, done: Arc::default(), total: AtomicUsize::new(0) }) })
    }

    /// The adapter's name.
    pub fn describe(&self) -> String {
        self.inner.dev.describe()
    }

    /// The longest motion the model makes, in feature frames (20 fps).
    #[wasm_bindgen(js_name = maxFrames)]
    pub fn max_frames(&self) -> usize {
        self.inner.model.cfg.max_frames
    }

    /// The sentence's token ids, [CLS] and [SEP] included.
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>, JsError> {
        self.inner.encoder.tokenize(text).map_err(|e| JsError::new(&e.to_string()))
    }

    /// [steps the GPU has finished, steps] of the running sample.
    pub fn progress(&self) -> Vec<f64> {
        vec![self.inner.done.load(Ordering::Relaxed) as f64, self.inner.total.load(Ordering::Relaxed) as f64]
    }

    /// Samples one interaction: person 1 says `text1` (the actor), person 2 `text2`; `sampler`
    /// is "ddim" (with `steps`) or "ddpm" (all 1000). Resolves to an [`Interaction`].
    pub fn sample(&self, text1: String, text2: String, sampler: String, steps: usize, frames: usize, seed: u32) -> js_sys::Promise {
        let inner = self.inner.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let started = js_sys::Date::now();
            let mut out = inner.sample(&text1, &text2, &sampler, steps, frames, seed.into()).await.map_err(|e| JsValue::from(js(e)))?;
            out.seconds = (js_sys::Date::now() - started) / 1000.0;
            Ok(out.into())
        })
    }
}

impl Inner {
    async fn sample(&self, text1: &str, text2: &str, sampler: &str, steps: usize, frames: usize, seed: u64) -> Result<Interaction> {
        let sampler = Sampler::from_flags(sampler, steps)?;
        let max = self.model.cfg.max_frames;
        if frames == 0 || frames > max {
            bail!("frames {frames} must be between 1 and the model's maximum of {max}");
        }
        let feats = self.encoder.encode(&[text1, text2])?.into_features();
        let items = [Wanted { texts: feats.iter().collect(), frames, given: None }];
        let opts = Options { seed, sampler, guidance: None, batch: 1, passes: 1 };
        self.done.store(0, Ordering::Relaxed);
        self.total.store(diffusion::timesteps(sampler).len(), Ordering::Relaxed);
        let run = sample::start(&self.model, &self.diff, &self.norm, &items, &[0], &opts, |done, total| {
            // At the sampler's own submits (and the last step), so that progress adds none.
            if done % diffusion::STEPS_PER_SUBMIT == 0 || done == total {
                let counter = self.done.clone();
                self.dev.when_done(move || counter.store(done, Ordering::Relaxed));
            }
        })?;
        let (motion, state) = (run.motion.to_vec_async().await, run.state.to_vec_async().await);
        let generated = run.finish(&motion, &state, &self.norm)?.remove(0);
        let (_, fitted) = generated.fitted_joints(0)?;
        Ok(Interaction {
            poses: fitted[0].len(),
            joints: sample::joints_array(&fitted)?,
            bvh: fitted.each_ref().map(|p| bvh::person_text(p, synth::FPS)),
            seconds: 0.0,
        })
    }
}

/// One generated interaction: the rigid skeleton fitted to both persons (as joints.npy and
/// the BVH files of `engine-cli sample` hold it).
#[wasm_bindgen]
pub struct Interaction {
    poses: usize,
    /// [2, poses, 22, 3], as joints.npy holds it.
    joints: npy::Array,
    bvh: [String; 2],
    seconds: f64,
}

#[wasm_bindgen]
impl Interaction {
    /// Poses per person (feature frames + 1).
    #[wasm_bindgen(getter)]
    pub fn poses(&self) -> usize {
        self.poses
    }

    /// Seconds from the call to the result.
    #[wasm_bindgen(getter)]
    pub fn seconds(&self) -> f64 {
        self.seconds
    }

    /// [2, poses, 22, 3] joint positions in metres, y up, both persons in one world frame.
    pub fn joints(&self) -> Vec<f32> {
        self.joints.data.clone()
    }

    /// Person `person`'s (0 or 1) BVH file.
    pub fn bvh(&self, person: usize) -> Result<String, JsError> {
        self.bvh.get(person).cloned().ok_or_else(|| JsError::new(&format!("person {person}: an interaction has persons 0 and 1")))
    }

    /// The joints as a .npy file.
    pub fn npy(&self) -> Vec<u8> {
        npy::to_bytes(&self.joints)
    }
}

/// The parent of each of the 22 joints (the root's entry, 0, is unused).
#[wasm_bindgen(js_name = skeletonParents)]
pub fn skeleton_parents() -> Vec<u32> {
    skeleton::PARENTS.iter().map(|&p| p as u32).collect()
}

fn js(e: anyhow::Error) -> JsError {
    JsError::new(&format!("{e:#}"))
}
