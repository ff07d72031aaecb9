//! The label font the plots and the video overlay draw text with: Debian's DejaVu Sans,
//! registered with plotters once per process.

use crate::error::SimError;
use plotters::style::FontStyle;

const FONT_PATHS: [&str; 2] =
    ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];

/// Registers DejaVu Sans as plotters' `sans-serif` (once; later calls return the first
/// call's outcome).
pub fn register_font() -> Result<(), SimError> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let bytes = FONT_PATHS.iter().find_map(|p| std::fs::read(p).ok()).ok_or_else(|| {
            "no DejaVuSans.ttf for plot labels; install Debian's fonts-dejavu-core (scripts/setup.sh does)".to_string()
        })?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| "DejaVuSans.ttf is not a usable font".to_string())
    })
    .clone()
    .map_err(SimError::MissingTool)
}
