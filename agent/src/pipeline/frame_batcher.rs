//! The frame batcher: one thread, shared by every camera retrieved frame by frame, that runs the frames waiting at
//! the encoder as one batch (config `embed_batch`).
//!
//! Why one thread for all cameras: the encoder is one (its pool has the PC's cores), so frames of several cameras
//! wait for it anyway; taken together, a pass over several frames costs less per frame than one pass each on an
//! f32 model (BENCHMARKS.md "Frames embedded in batches"). A frame never waits for others to arrive: the batcher
//! takes what is queued when the encoder comes free, one frame or up to `embed_batch`.

use anyhow::{anyhow, Result};
use crossbeam_channel::{Receiver, Sender};
use failrag_method::embedder::Embedder;
use image::RgbImage;
use std::sync::Arc;

/// One frame to embed, and where its result goes (with its place in the caller's list).
struct Request {
    image: Arc<RgbImage>,
    place: usize,
    reply: Sender<(usize, Result<Vec<f32>>)>,
}

/// The cameras' handle on the batcher thread; the thread ends when the last handle is dropped.
pub struct FrameBatcher {
    requests: Sender<Request>,
}

impl FrameBatcher {
    /// Starts the batcher thread on `embedder`, passes of up to its `max_batch` frames. A panic in the thread (a
    /// bug) is the agent's fatal error, like any stage's.
    pub(crate) fn start(embedder: Arc<dyn Embedder>, fatal: &Arc<super::stage::Fatal>) -> Result<Self> {
        let (requests, queue) = crossbeam_channel::unbounded::<Request>();
        let max = embedder.max_batch().max(1);
        // Joined by nobody: it ends once every camera's frame embedder (and the shared state) let go of the handle.
        let _ = super::stage::spawn("frame-batcher", "all", fatal, move || serve(&*embedder, max, &queue))?;
        tracing::info!(max_batch = max, "frame batcher started");
        Ok(Self { requests })
    }

    /// The raw embedding of each image, in order; the images go into the batcher's queue together, so a camera
    /// whose frames queued up has them embedded in one pass.
    pub(crate) fn embed_raw(&self, images: Vec<Arc<RgbImage>>) -> Vec<Result<Vec<f32>>> {
        let count = images.len();
        let (reply, results) = crossbeam_channel::bounded(count);
        let mut results_by_place: Vec<Option<Result<Vec<f32>>>> = (0..count).map(|_| None).collect();
        for (place, image) in images.into_iter().enumerate() {
            if self.requests.send(Request { image, place, reply: reply.clone() }).is_err() {
                results_by_place[place] = Some(Err(anyhow!("the frame batcher has stopped")));
            }
        }
        drop(reply);
        // Ends when every request sent was answered (or its reply sender dropped with the batcher).
        for (place, result) in results.iter() {
            if let Some(slot) = results_by_place.get_mut(place) {
                *slot = Some(result);
            }
        }
        results_by_place
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Err(anyhow!("the frame batcher stopped before embedding the frame"))))
            .collect()
    }
}

/// The batcher's loop: waits for a frame, takes every frame already queued behind it up to `max`, embeds them in
/// one call, answers each.
fn serve(embedder: &dyn Embedder, max: usize, queue: &Receiver<Request>) {
    while let Ok(first) = queue.recv() {
        let batch = super::stage::with_queued(first, queue, max);
        let images: Vec<&RgbImage> = batch.iter().map(|r| &*r.image).collect();
        let t = std::time::Instant::now();
        let mut results = embedder.embed_raw_batch(&images).into_iter();
        tracing::trace!(frames = batch.len(), ms = t.elapsed().as_secs_f64() * 1e3, "frames embedded together");
        for request in batch {
            let result = results.next().unwrap_or_else(|| Err(anyhow!("the encoder returned fewer embeddings")));
            // A camera that stopped waiting (its pipeline ended) needs no answer.
            let _ = request.reply.send((request.place, result));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use failrag_index::ModelIdentity;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;

    /// An encoder whose embedding of an image is its first pixel, that records the size of every pass and holds
    /// its first pass until told, so that frames queue up behind it.
    struct Recording {
        passes: Mutex<Vec<usize>>,
        gate: Mutex<Option<crossbeam_channel::Receiver<()>>>,
        calls: AtomicUsize,
    }

    impl Embedder for Recording {
        fn embed_raw(&self, image: &RgbImage) -> Result<Vec<f32>> {
            Ok(image.get_pixel(0, 0).0.iter().map(|&v| v as f32).collect())
        }
        fn identity(&self) -> ModelIdentity {
            ModelIdentity { name: "recording".into(), sha256: String::new(), input_size: 1, embedding_dim: 3 }
        }
        fn embed_raw_batch(&self, images: &[&RgbImage]) -> Vec<Result<Vec<f32>>> {
            if self.calls.fetch_add(1, Ordering::SeqCst) == 0 {
                if let Some(gate) = self.gate.lock().expect("gate").take() {
                    let _ = gate.recv();
                }
            }
            self.passes.lock().expect("passes").push(images.len());
            images
                .iter()
                .map(|i| if i.get_pixel(0, 0).0[0] == 13 { Err(anyhow!("pixel 13")) } else { self.embed_raw(i) })
                .collect()
        }
        fn max_batch(&self) -> usize {
            4
        }
    }

    fn frame(v: u8) -> Arc<RgbImage> {
        Arc::new(RgbImage::from_pixel(2, 2, image::Rgb([v, v, v])))
    }

    #[test]
    fn queued_frames_go_through_together_in_order_and_errors_stay_with_their_frame() {
        let (open, gate) = crossbeam_channel::bounded(1);
        let encoder =
            Arc::new(Recording { passes: Mutex::default(), gate: Mutex::new(Some(gate)), calls: AtomicUsize::new(0) });
        let fatal = Arc::new(super::super::stage::Fatal::new(Arc::default()));
        let batcher = Arc::new(FrameBatcher::start(encoder.clone(), &fatal).expect("starts"));
        // One frame holds the encoder; six more queue up from two cameras meanwhile.
        let first = {
            let b = Arc::clone(&batcher);
            std::thread::spawn(move || b.embed_raw(vec![frame(1)]))
        };
        while encoder.calls.load(Ordering::SeqCst) == 0 {
            std::thread::yield_now();
        }
        let cameras: Vec<_> = [[2u8, 3, 13], [5, 6, 7]]
            .into_iter()
            .map(|values| {
                let b = Arc::clone(&batcher);
                std::thread::spawn(move || b.embed_raw(values.iter().map(|&v| frame(v)).collect()))
            })
            .collect();
        // Both cameras' frames are queued before the encoder comes free.
        std::thread::sleep(std::time::Duration::from_millis(200));
        open.send(()).expect("open");
        let got = first.join().expect("first");
        assert_eq!(got[0].as_ref().expect("embeds"), &vec![1.0; 3]);
        for (values, handle) in [[2u8, 3, 13], [5, 6, 7]].into_iter().zip(cameras) {
            let results = handle.join().expect("camera");
            for (v, r) in values.iter().zip(&results) {
                match v {
                    13 => assert!(format!("{:#}", r.as_ref().expect_err("fails")).contains("pixel 13")),
                    _ => assert_eq!(r.as_ref().expect("embeds"), &vec![*v as f32; 3], "frame {v}"),
                }
            }
        }
        let passes = encoder.passes.lock().expect("passes").clone();
        assert_eq!(passes.iter().sum::<usize>(), 7, "{passes:?}");
        assert_eq!(passes[0], 1, "{passes:?}");
        assert_eq!(&passes[1..], &[4, 2], "six queued frames: a pass of four, then two: {passes:?}");
        assert!(fatal.first().is_none());
    }

    #[test]
    fn a_stopped_batcher_fails_each_frame_with_a_reason() {
        let (requests, queue) = crossbeam_channel::unbounded::<Request>();
        drop(queue);
        let batcher = FrameBatcher { requests };
        let results = batcher.embed_raw(vec![frame(1), frame(2)]);
        assert_eq!(results.len(), 2);
        for r in results {
            assert!(format!("{:#}", r.expect_err("fails")).contains("stopped"));
        }
    }
}
