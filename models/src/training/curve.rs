//! The learning-curve PNG of a run: training losses (smoothed) and the
//! validation action MSE against optimizer steps, drawn with plotters.

use std::path::Path;

use plotters::prelude::*;

use super::LogLine;
use crate::error::{ModelError, Result};

/// Fonts tried for the axis labels (Debian's fonts-dejavu-core, on every
/// machine of ours); without one the curve is drawn without text.
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

fn register_font() -> bool {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *REGISTERED.get_or_init(|| {
        for path in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Exponential moving average, so a noisy per-batch loss reads as a curve.
fn smooth(values: &[(f64, f64)], alpha: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(values.len());
    let mut acc = None;
    for &(x, y) in values {
        let v = match acc {
            None => y,
            Some(a) => alpha * y + (1.0 - alpha) * a,
        };
        acc = Some(v);
        out.push((x, v));
    }
    out
}

fn plot_err(e: impl std::fmt::Display) -> ModelError {
    ModelError::InvalidConfig(format!("cannot draw the learning curve: {e}"))
}

type Area<'b> = DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>;
type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// Axes from 0 to `x_max` steps and 0 to a little over `y_max`, with a caption
/// and a mesh when a font is available.
fn axes<'a, 'b>(
    area: &'a Area<'b>,
    caption: &str,
    x_max: f64,
    y_max: f64,
    text: bool,
) -> Result<Chart<'a, 'b>> {
    let mut builder = ChartBuilder::on(area);
    builder.margin(12);
    if text {
        builder
            .caption(caption, ("sans-serif", 18))
            .x_label_area_size(30)
            .y_label_area_size(52);
    }
    let mut chart = builder
        .build_cartesian_2d(0.0..x_max, 0.0..y_max * 1.05)
        .map_err(plot_err)?;
    if text {
        chart
            .configure_mesh()
            .x_desc("step")
            .x_labels(6)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .draw()
            .map_err(plot_err)?;
    }
    Ok(chart)
}

/// Draws `log` into a `width`×`height` PNG at `path`.
pub fn write_curve(log: &[LogLine], title: &str, path: &Path) -> Result<()> {
    let (width, height) = (900u32, 420u32);
    let mut buf = vec![255u8; (width * height * 3) as usize];
    let text = register_font();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let (left, right) = root.split_horizontally(width / 2);
        let series = |f: fn(&LogLine) -> Option<f64>| -> Vec<(f64, f64)> {
            log.iter()
                .filter_map(|l| f(l).map(|v| (l.step as f64, v)))
                .collect()
        };
        let action = smooth(&series(|l| Some(l.action_loss)), 0.05);
        let motion = smooth(&series(|l| l.motion_loss), 0.05);
        let val = series(|l| l.val_action_mse);
        let max_step = log.last().map(|l| l.step as f64).unwrap_or(1.0).max(1.0);
        let top = action
            .iter()
            .chain(&motion)
            .map(|p| p.1)
            .fold(0.0f64, f64::max)
            .max(1e-3);

        let mut chart = axes(
            &left,
            &format!("{title}: training loss"),
            max_step,
            top,
            text,
        )?;
        let a = chart
            .draw_series(LineSeries::new(action, &BLUE))
            .map_err(plot_err)?;
        if text {
            a.label("action tokens")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLUE));
        }
        if !motion.is_empty() {
            let m = chart
                .draw_series(LineSeries::new(motion, &RED))
                .map_err(plot_err)?;
            if text {
                m.label("next-motion tokens")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED));
            }
        }
        if text {
            chart
                .configure_series_labels()
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()
                .map_err(plot_err)?;
        }

        let val_top = val.iter().map(|p| p.1).fold(0.0f64, f64::max).max(1e-4);
        let mut chart = axes(
            &right,
            "validation action MSE (normalized)",
            max_step,
            val_top,
            text,
        )?;
        chart
            .draw_series(LineSeries::new(val.clone(), &BLACK))
            .map_err(plot_err)?;
        chart
            .draw_series(val.iter().map(|&p| Circle::new(p, 3, BLACK.filled())))
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    let img = image::RgbImage::from_raw(width, height, buf).expect("buffer has the size");
    img.save(path).map_err(plot_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_starts_at_the_first_value_and_follows() {
        let s = smooth(&[(0.0, 4.0), (1.0, 0.0), (2.0, 0.0)], 0.5);
        assert_eq!(s, vec![(0.0, 4.0), (1.0, 2.0), (2.0, 1.0)]);
    }
}
