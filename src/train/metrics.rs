//! Metrics of a run: one JSON object per line in `metrics.jsonl` and the same rows in
//! `metrics.csv`, with stable names (cleanrl's: `charts/episode_reward`, `losses/critic`,
//! `perf/env_steps_per_s`, ...). The CSV header is fixed by the first row; every later row has
//! the same columns (a missing value is written empty, a new name is an error in the code).

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::{Context, Result};

/// One row: (name, value) in the order they should appear.
pub type Row = Vec<(&'static str, f64)>;

pub struct MetricsWriter {
    jsonl: BufWriter<File>,
    csv: BufWriter<File>,
    columns: Option<Vec<&'static str>>,
}

impl MetricsWriter {
    /// Open `dir/metrics.jsonl` and `dir/metrics.csv`, appending when `append` (a resumed run).
    pub fn open(dir: &Path, append: bool) -> Result<Self> {
        let open = |name: &str| -> Result<BufWriter<File>> {
            let p = dir.join(name);
            let f = OpenOptions::new()
                .create(true)
                .append(append)
                .write(true)
                .truncate(!append)
                .open(&p)
                .with_context(|| format!("opening {}", p.display()))?;
            Ok(BufWriter::new(f))
        };
        let csv_exists = append
            && dir
                .join("metrics.csv")
                .metadata()
                .map(|m| m.len() > 0)
                .unwrap_or(false);
        let mut w = MetricsWriter {
            jsonl: open("metrics.jsonl")?,
            csv: open("metrics.csv")?,
            columns: None,
        };
        if csv_exists {
            // The header is already there; columns are fixed by the first row we write (same code
            // ⇒ same names).
            w.columns = Some(Vec::new());
        }
        Ok(w)
    }

    /// Append one row to both files and flush them.
    pub fn write(&mut self, row: &Row) -> Result<()> {
        let mut obj = serde_json::Map::new();
        for (k, v) in row {
            obj.insert(
                (*k).into(),
                serde_json::Number::from_f64(*v).map_or(serde_json::Value::Null, Into::into),
            );
        }
        writeln!(self.jsonl, "{}", serde_json::Value::Object(obj))?;
        match &self.columns {
            None => {
                let cols: Vec<&'static str> = row.iter().map(|(k, _)| *k).collect();
                writeln!(self.csv, "{}", cols.join(","))?;
                self.columns = Some(cols);
            }
            Some(c) if c.is_empty() => {
                self.columns = Some(row.iter().map(|(k, _)| *k).collect());
            }
            Some(_) => {}
        }
        let cols = self.columns.as_ref().expect("set above");
        let line: Vec<String> = cols
            .iter()
            .map(|c| {
                row.iter()
                    .find(|(k, _)| k == c)
                    .map(|(_, v)| {
                        if v.is_finite() {
                            format!("{v}")
                        } else {
                            String::new()
                        }
                    })
                    .unwrap_or_default()
            })
            .collect();
        writeln!(self.csv, "{}", line.join(","))?;
        self.jsonl.flush()?;
        self.csv.flush()?;
        Ok(())
    }
}

/// Read every row of a `metrics.jsonl` (for plots and tests): (name → value) maps in order.
pub fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Map<String, serde_json::Value>>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| match serde_json::from_str(l) {
            Ok(serde_json::Value::Object(m)) => Ok(m),
            _ => anyhow::bail!("{}: line {} is not a JSON object", path.display(), i + 1),
        })
        .collect()
}
