//! `run --video`: one episode of the closed loop as a moving picture.
//!
//! MuJoCo renders the plant offscreen through EGL. With Mesa's EGL and its software
//! rasteriser (llvmpipe) that needs no GPU, no X server and no window: the same code runs on
//! a laptop, a CI runner and a cluster node. (OSMesa would do too, but MuJoCo's Rust binding
//! speaks EGL, and Debian's Mesa ships EGL by default.) The filter's belief is drawn over the
//! plant as a translucent ghost: the decoder's observation mapped back to joint positions
//! ([`Task::positions_from_obs`]). A text overlay gives the tick, the newest frame's delay,
//! the staleness, the lag and the return so far.
//!
//! Rendering cannot change the run: the closed loop only records [`VideoTick`]s, and the
//! frames are drawn afterwards with a MuJoCo model and data of their own. Frames are encoded
//! as a GIF in-process, or as an MP4 by Debian's `ffmpeg` when it is installed.

use crate::error::SimError;
use crate::plant::Task;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// Largest frame: MuJoCo's default offscreen buffer (`visual/global offwidth x offheight`),
/// which the gymnasium task files keep.
pub const MAX_SIZE: (u32, u32) = (640, 480);
/// Smallest frame side that still shows the body and one overlay line.
pub const MIN_SIDE: u32 = 32;
/// Highest frame rate: GIF delays are in hundredths of a second, and viewers slow delays
/// below 2/100 s down to 10/100 s.
pub const MAX_FPS: u32 = 50;
/// Most frames in one video; a longer episode is subsampled (played faster), not refused.
pub const MAX_FRAMES: usize = 3000;
/// Longest stretch of an episode a video can show, in seconds of plant time.
pub const MAX_SECONDS: f64 = 3600.0;

/// The ghost's colour: translucent blue, so the plant shows through it.
const GHOST_RGBA: [f32; 4] = [0.25, 0.55, 1.0, 0.4];

/// Container of the video file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum VideoFormat {
    /// Animated GIF, encoded in-process (no tool needed).
    Gif,
    /// H.264 in MP4, encoded by `ffmpeg` (Debian's `ffmpeg` package).
    Mp4,
}

impl VideoFormat {
    /// The file the video is written to in the run's output folder.
    pub fn file_name(self) -> &'static str {
        match self {
            VideoFormat::Gif => "video.gif",
            VideoFormat::Mp4 => "video.mp4",
        }
    }
}

/// What `--video` draws and how.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoOptions {
    /// Container.
    pub format: VideoFormat,
    /// Episode shown (0-based).
    pub episode: usize,
    /// Frame width and height in pixels.
    pub size: (u32, u32),
    /// Frames per second of playback.
    pub fps: u32,
    /// At most this many frames: a longer episode is subsampled.
    pub max_frames: usize,
    /// Show only the episode's first seconds (plant time); `None`: all of it.
    pub seconds: Option<f64>,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions {
            format: VideoFormat::Gif,
            episode: 0,
            size: (320, 240),
            fps: 20,
            max_frames: 600,
            seconds: None,
        }
    }
}

/// Parses `WIDTHxHEIGHT` (`320x240`).
pub fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{text}` is not WIDTHxHEIGHT (e.g. 320x240)"))?;
    let side = |s: &str| {
        s.trim().parse::<u32>().map_err(|_| format!("`{text}`: `{s}` is not a pixel count"))
    };
    Ok((side(w)?, side(h)?))
}

impl VideoOptions {
    /// Checks every option against its range (and, for MP4, that `ffmpeg` is there) before
    /// any simulation runs, for a run of `episodes` episodes.
    pub fn check(&self, episodes: usize) -> Result<(), SimError> {
        let (w, h) = self.size;
        if !(MIN_SIDE..=MAX_SIZE.0).contains(&w) || !(MIN_SIDE..=MAX_SIZE.1).contains(&h) {
            return Err(SimError::BadOption(format!(
                "--video-size {w}x{h} is out of range: {MIN_SIDE}x{MIN_SIDE} to {}x{} (MuJoCo's offscreen buffer)",
                MAX_SIZE.0, MAX_SIZE.1
            )));
        }
        if self.format == VideoFormat::Mp4 && (w % 2 == 1 || h % 2 == 1) {
            return Err(SimError::BadOption(format!(
                "--video-size {w}x{h}: an MP4 (H.264, 4:2:0) needs an even width and height"
            )));
        }
        if !(1..=MAX_FPS).contains(&self.fps) {
            return Err(SimError::BadOption(format!(
                "--video-fps {} is out of range: 1 to {MAX_FPS}",
                self.fps
            )));
        }
        if !(1..=MAX_FRAMES).contains(&self.max_frames) {
            return Err(SimError::BadOption(format!(
                "--video-max-frames {} is out of range: 1 to {MAX_FRAMES}",
                self.max_frames
            )));
        }
        if let Some(s) = self.seconds.filter(|s| !(*s > 0.0 && *s <= MAX_SECONDS)) {
            return Err(SimError::BadOption(format!(
                "--video-seconds {s} is out of range: more than 0, at most {MAX_SECONDS}"
            )));
        }
        if self.episode >= episodes {
            return Err(SimError::BadOption(format!(
                "--video-episode {} is out of range: the run has {episodes} episode{} (0 to {})",
                self.episode,
                if episodes == 1 { "" } else { "s" },
                episodes.saturating_sub(1)
            )));
        }
        if self.format == VideoFormat::Mp4 && find_on_path("ffmpeg").is_none() {
            return Err(SimError::MissingTool(
                "--video-format mp4 needs ffmpeg, which is not on PATH (Debian: apt-get install ffmpeg); the default gif needs no tool".into(),
            ));
        }
        Ok(())
    }
}

fn find_on_path(tool: &str) -> Option<std::path::PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join(tool)).find(|p| p.is_file())
}

/// What the closed loop records of each tick of the episode a video shows.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoTick {
    /// Control tick.
    pub tick: u64,
    /// The plant's joint positions at the tick (the state its observation was taken from).
    pub qpos: Vec<f64>,
    /// The decoder's observation of the belief the controller acted on (`None` without a
    /// decoder).
    pub belief_obs: Option<Vec<f32>>,
    /// Delay in ticks of the newest frame received so far, when it arrived.
    pub newest_delay: Option<u64>,
    /// Ticks since the newest received frame was emitted.
    pub staleness: Option<u64>,
    /// Ticks between now and the oldest missing observation (`t - kappa`).
    pub kappa_lag: u64,
    /// Return up to and including this tick's reward.
    pub return_so_far: f64,
}

/// Which ticks become frames: every `stride`-th of the first `shown`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Timeline {
    /// Ticks shown (from the episode's start).
    pub shown: usize,
    /// Ticks per frame.
    pub stride: usize,
    /// Frames.
    pub frames: usize,
    /// Playback speed against plant time (1: real time).
    pub speedup: f64,
}

impl Timeline {
    /// Plans `ticks` ticks of `dt` seconds: real time at the frame rate where the frame
    /// budget allows, else subsampled to fit it.
    pub fn plan(ticks: usize, dt: f64, opts: &VideoOptions) -> Timeline {
        let shown = opts.seconds.map_or(ticks, |s| ((s / dt).ceil() as usize).max(1)).min(ticks);
        let real_time = ((1.0 / (dt * opts.fps as f64)).round() as usize).max(1);
        let stride = real_time.max(shown.div_ceil(opts.max_frames));
        let frames = shown.div_ceil(stride);
        Timeline { shown, stride, frames, speedup: stride as f64 * dt * opts.fps as f64 }
    }
}

/// MuJoCo's offscreen renderer for one task, with a second, translucent copy of the body.
pub struct SceneRenderer {
    renderer: MjRenderer,
    plant: MjData<Arc<MjModel>>,
    ghost: MjData<Arc<MjModel>>,
    camera: MjvCamera,
    size: (u32, u32),
}

fn render_err(e: impl std::fmt::Display) -> SimError {
    SimError::Mujoco(format!(
        "offscreen rendering (EGL): {e}; it needs Mesa's EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri; scripts/setup.sh installs them)"
    ))
}

impl SceneRenderer {
    /// Opens an offscreen context of `size` pixels for `task` (its XML from `assets`). The
    /// camera is the task's own tracking camera `track` where it has one, else MuJoCo's
    /// default free camera.
    pub fn new(task: Task, assets: &Path, size: (u32, u32)) -> Result<SceneRenderer, SimError> {
        let xml = assets.join(task.xml_file());
        let load = || {
            MjModel::from_xml(&xml).map_err(|e| SimError::Mujoco(format!("{}: {e}", xml.display())))
        };
        let model = Arc::new(load()?);
        let mut ghost_model = load()?;
        // A geom colour other than MuJoCo's default also overrides a material's colour.
        ghost_model.geom_rgba_mut().iter_mut().for_each(|c| *c = GHOST_RGBA);
        let camera = match model.name_to_id(MjtObjBase::mjOBJ_CAMERA, "track") {
            Some(id) => MjvCamera::new_fixed(id),
            None => MjvCamera::new_free(&model),
        };
        let renderer = MjRenderer::builder()
            .width(size.0)
            .height(size.1)
            .camera(camera.clone())
            .num_visual_user_geom(model.ffi().ngeom as u32 + 16)
            .build(&model)
            .map_err(render_err)?;
        let plant = MjData::new(model);
        let ghost = MjData::new(Arc::new(ghost_model));
        Ok(SceneRenderer { renderer, plant, ghost, camera, size })
    }

    /// Frame size in pixels.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    /// Renders the plant at `qpos` and, if given, the ghost at `ghost`: RGB rows, top first.
    pub fn render(&mut self, qpos: &[f64], ghost: Option<&[f64]>) -> Result<&[u8], SimError> {
        let nq = self.plant.qpos().len();
        if qpos.len() != nq || ghost.is_some_and(|g| g.len() != nq) {
            return Err(SimError::BadInput(format!("a rendered state needs {nq} positions")));
        }
        self.plant.qpos_mut().copy_from_slice(qpos);
        self.plant.forward();
        self.renderer.sync_data(&mut self.plant).map_err(render_err)?;
        let scene = self.renderer.user_scene_mut();
        match ghost {
            Some(g) => {
                self.ghost.qpos_mut().copy_from_slice(g);
                self.ghost.forward();
                // Only the moving bodies: the floor and the lights are the plant's.
                let mut camera = self.camera.clone();
                scene.update_with_catmask(
                    &mut self.ghost,
                    &MjvOption::default(),
                    &MjvPerturb::default(),
                    &mut camera,
                    MjtCatBit::mjCAT_DYNAMIC as i32,
                );
            }
            None => scene.clear_geom(),
        }
        self.renderer.render().map_err(render_err)?;
        self.renderer.rgb_flat().ok_or_else(|| render_err("no RGB buffer"))
    }
}

/// Draws `lines` (text and colour) over the top left of an RGB frame, on a dark band.
fn draw_overlay(
    rgb: &mut [u8],
    size: (u32, u32),
    lines: &[(String, [u8; 3])],
) -> Result<(), SimError> {
    use plotters::prelude::*;
    crate::font::register_font()?;
    let err = |e: &dyn std::fmt::Display| SimError::OutputFailed(format!("video overlay: {e}"));
    let font_px = (size.1 / 20).clamp(8, 24);
    let line_px = font_px as i32 + 3;
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    let band = (lines.len() as i32 * line_px + 4).min(size.1 as i32);
    root.draw(&Rectangle::new([(0, 0), (size.0 as i32, band)], RGBAColor(0, 0, 0, 0.55).filled()))
        .map_err(|e| err(&e))?;
    for (i, (text, c)) in lines.iter().enumerate() {
        let style = ("sans-serif", font_px).into_font().color(&RGBColor(c[0], c[1], c[2]));
        root.draw(&Text::new(text.as_str(), (4, 2 + i as i32 * line_px), style))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The overlay's lines for one frame.
fn overlay_lines(
    t: &VideoTick,
    episode_ticks: usize,
    ghost: bool,
    random_weights: bool,
    speedup: f64,
) -> Vec<(String, [u8; 3])> {
    const WHITE: [u8; 3] = [255, 255, 255];
    let or_dash = |v: Option<u64>| v.map_or("-".to_string(), |v| v.to_string());
    let mut lines = vec![
        (
            format!(
                "tick {}/{}   return {:.1}{}",
                t.tick,
                episode_ticks,
                t.return_so_far,
                if (speedup - 1.0).abs() > 0.05 {
                    format!("   x{speedup:.1} speed")
                } else {
                    String::new()
                }
            ),
            WHITE,
        ),
        (
            format!(
                "newest frame (ticks): delay {}  stale {}  lag {}",
                or_dash(t.newest_delay),
                or_dash(t.staleness),
                t.kappa_lag
            ),
            WHITE,
        ),
    ];
    // The closed loop records a decoded belief at every tick or, without a decoder, at none.
    lines.push(if ghost {
        ("blue ghost: the filter's belief".into(), [150, 190, 255])
    } else {
        ("no ghost: the blob has no decoder".into(), [200, 200, 200])
    });
    if random_weights {
        lines.push(("RANDOM WEIGHTS (untrained)".into(), [255, 80, 80]));
    }
    lines
}

/// What writing a video measured.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoReport {
    /// The plan of ticks to frames.
    pub timeline: Timeline,
    /// Frames in which the ghost was drawn (none: the blob has no decoder).
    pub ghost_frames: usize,
    /// Rendered frames per second (MuJoCo and the overlay, without encoding).
    pub render_fps: f64,
    /// Size of the file in bytes.
    pub bytes: u64,
}

/// Renders the recorded `ticks` of one episode (ticks of `dt` seconds) and writes the video
/// to `path` (a file in the run's staged output folder, which is renamed in as a unit).
pub fn write_video(
    path: &Path,
    renderer: &mut SceneRenderer,
    task: Task,
    dt: f64,
    ticks: &[VideoTick],
    opts: &VideoOptions,
    random_weights: bool,
) -> Result<VideoReport, SimError> {
    let timeline = Timeline::plan(ticks.len(), dt, opts);
    let size = renderer.size();
    let mut sink = match opts.format {
        VideoFormat::Gif => Sink::gif(path, size, opts.fps)?,
        VideoFormat::Mp4 => Sink::mp4(path, size, opts.fps)?,
    };
    let (mut render_secs, mut ghost_frames) = (0.0, 0);
    let mut frame = Vec::new();
    for t in ticks.iter().take(timeline.shown).step_by(timeline.stride) {
        let start = Instant::now();
        let belief: Option<Vec<f64>> =
            t.belief_obs.as_ref().map(|o| o.iter().map(|v| *v as f64).collect());
        let ghost_qpos = belief.and_then(|o| task.positions_from_obs(&o, &t.qpos));
        let ghost = ghost_qpos.is_some();
        ghost_frames += usize::from(ghost);
        frame.clear();
        frame.extend_from_slice(renderer.render(&t.qpos, ghost_qpos.as_deref())?);
        let lines = overlay_lines(t, ticks.len(), ghost, random_weights, timeline.speedup);
        draw_overlay(&mut frame, size, &lines)?;
        render_secs += start.elapsed().as_secs_f64();
        sink.push(&frame)?;
    }
    sink.finish()?;
    let bytes = std::fs::metadata(path).map_err(|e| SimError::Io(path.to_path_buf(), e))?.len();
    Ok(VideoReport {
        timeline,
        ghost_frames,
        render_fps: timeline.frames as f64 / render_secs.max(1e-9),
        bytes,
    })
}

/// An encoder the frames stream into.
enum Sink {
    Gif {
        encoder: gif::Encoder<std::io::BufWriter<std::fs::File>>,
        size: (u32, u32),
        delay_cs: u16,
        path: std::path::PathBuf,
    },
    Mp4 {
        child: std::process::Child,
        path: std::path::PathBuf,
    },
}

impl Sink {
    fn gif(path: &Path, size: (u32, u32), fps: u32) -> Result<Sink, SimError> {
        let io = |e: std::io::Error| SimError::Io(path.to_path_buf(), e);
        let gif_err =
            |e: gif::EncodingError| SimError::OutputFailed(format!("{}: GIF: {e}", path.display()));
        let file = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
        let mut encoder =
            gif::Encoder::new(file, size.0 as u16, size.1 as u16, &[]).map_err(gif_err)?;
        encoder.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        let delay_cs = (100.0 / fps as f64).round() as u16;
        Ok(Sink::Gif { encoder, size, delay_cs, path: path.to_path_buf() })
    }

    fn mp4(path: &Path, size: (u32, u32), fps: u32) -> Result<Sink, SimError> {
        let ffmpeg = find_on_path("ffmpeg").ok_or_else(|| {
            SimError::MissingTool("--video-format mp4 needs ffmpeg, which is not on PATH".into())
        })?;
        // One thread and bit-exact flags: the same frames give the same file.
        let child = std::process::Command::new(ffmpeg)
            .args(["-loglevel", "error", "-nostdin", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{}x{}", size.0, size.1), "-framerate", &fps.to_string()])
            .args(["-i", "pipe:0", "-c:v", "libx264", "-threads", "1", "-pix_fmt", "yuv420p"])
            .args(["-fflags", "+bitexact", "-flags", "+bitexact", "-f", "mp4"])
            .arg(path)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .map_err(|e| SimError::Io(path.to_path_buf(), e))?;
        Ok(Sink::Mp4 { child, path: path.to_path_buf() })
    }

    fn push(&mut self, rgb: &[u8]) -> Result<(), SimError> {
        match self {
            Sink::Gif { encoder, size, delay_cs, path } => {
                // NeuQuant palette per frame (deterministic); speed 10 is gif's balance of
                // colour quality and time.
                let mut frame = gif::Frame::from_rgb_speed(size.0 as u16, size.1 as u16, rgb, 10);
                frame.delay = *delay_cs;
                encoder
                    .write_frame(&frame)
                    .map_err(|e| SimError::OutputFailed(format!("{}: GIF: {e}", path.display())))
            }
            Sink::Mp4 { child, path } => {
                let stdin = child.stdin.as_mut().ok_or_else(|| {
                    SimError::OutputFailed(format!("{}: ffmpeg has no input pipe", path.display()))
                })?;
                stdin.write_all(rgb).map_err(|e| SimError::Io(path.to_path_buf(), e))
            }
        }
    }

    fn finish(self) -> Result<(), SimError> {
        match self {
            Sink::Gif { encoder, path, .. } => {
                let file = encoder.into_inner().map_err(|e| SimError::Io(path.clone(), e))?;
                let file =
                    file.into_inner().map_err(|e| SimError::Io(path.clone(), e.into_error()))?;
                file.sync_all().map_err(|e| SimError::Io(path, e))
            }
            Sink::Mp4 { mut child, path } => {
                drop(child.stdin.take());
                let out = child.wait_with_output().map_err(|e| SimError::Io(path.clone(), e))?;
                if out.status.success() {
                    Ok(())
                } else {
                    Err(SimError::OutputFailed(format!(
                        "{}: ffmpeg failed ({}): {}",
                        path.display(),
                        out.status,
                        String::from_utf8_lossy(&out.stderr).trim()
                    )))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_and_refuse() {
        assert_eq!(parse_size("320x240"), Ok((320, 240)));
        assert_eq!(parse_size("64X48"), Ok((64, 48)));
        assert!(parse_size("320").is_err());
        assert!(parse_size("ax240").is_err());
        assert!(parse_size("99999999999x2").is_err());
    }

    #[test]
    fn options_are_range_checked() {
        let ok = VideoOptions::default();
        assert!(ok.check(1).is_ok());
        let bad = [
            VideoOptions { size: (0, 0), ..ok.clone() },
            VideoOptions { size: (641, 480), ..ok.clone() },
            VideoOptions { size: (320, 31), ..ok.clone() },
            VideoOptions { fps: 0, ..ok.clone() },
            VideoOptions { fps: MAX_FPS + 1, ..ok.clone() },
            VideoOptions { max_frames: 0, ..ok.clone() },
            VideoOptions { seconds: Some(0.0), ..ok.clone() },
            VideoOptions { seconds: Some(f64::NAN), ..ok.clone() },
            VideoOptions { episode: 1, ..ok.clone() },
            VideoOptions { format: VideoFormat::Mp4, size: (321, 240), ..ok.clone() },
        ];
        for b in bad {
            assert!(matches!(b.check(1), Err(SimError::BadOption(_))), "{b:?} passed");
        }
    }

    #[test]
    fn the_overlay_names_random_weights_and_a_missing_ghost() {
        let t = VideoTick {
            tick: 7,
            qpos: vec![0.0; 9],
            belief_obs: None,
            newest_delay: Some(3),
            staleness: None,
            kappa_lag: 4,
            return_so_far: 12.345,
        };
        let text = |g, random, speed| -> Vec<String> {
            overlay_lines(&t, 1000, g, random, speed).into_iter().map(|(l, _)| l).collect()
        };
        let lines = text(false, true, 2.0);
        assert_eq!(lines[0], "tick 7/1000   return 12.3   x2.0 speed");
        assert_eq!(lines[1], "newest frame (ticks): delay 3  stale -  lag 4");
        assert_eq!(lines[2], "no ghost: the blob has no decoder");
        assert_eq!(lines[3], "RANDOM WEIGHTS (untrained)");
        let lines = text(true, false, 1.0);
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[0], "tick 7/1000   return 12.3");
        assert_eq!(lines[2], "blue ghost: the filter's belief");
    }

    #[test]
    fn timeline_is_real_time_until_the_frame_budget_then_subsamples() {
        let o = VideoOptions::default();
        // HalfCheetah: 20 ticks per second at 20 fps: every tick, real time.
        let t = Timeline::plan(1000, 0.05, &o);
        assert_eq!((t.shown, t.stride, t.frames), (1000, 2, 500));
        assert!((t.speedup - 2.0).abs() < 1e-9);
        let t = Timeline::plan(1000, 0.05, &VideoOptions { max_frames: 2000, ..o.clone() });
        assert_eq!((t.stride, t.frames), (1, 1000));
        assert!((t.speedup - 1.0).abs() < 1e-9);
        // 125 ticks per second at 20 fps: every 6th tick.
        let t = Timeline::plan(1000, 0.008, &VideoOptions { max_frames: 2000, ..o.clone() });
        assert_eq!(t.stride, 6);
        // The first 3 seconds only.
        let t = Timeline::plan(1000, 0.05, &VideoOptions { seconds: Some(3.0), ..o.clone() });
        assert_eq!((t.shown, t.stride, t.frames), (60, 1, 60));
        // Short episodes and seconds beyond the episode.
        let t = Timeline::plan(7, 0.05, &VideoOptions { seconds: Some(100.0), ..o });
        assert_eq!((t.shown, t.frames), (7, 7));
    }
}
