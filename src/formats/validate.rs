//! Placeholder (replaced by the validators by kind).
use super::FormatError;
use std::io::Read;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FileKind { Scan, Trajectory, TrajectoryAccuracy, GnssBase, Checkpoints, Targets }
impl FileKind {
    pub const ALL: [FileKind; 6] = [FileKind::Scan, FileKind::Trajectory, FileKind::TrajectoryAccuracy, FileKind::GnssBase, FileKind::Checkpoints, FileKind::Targets];
    pub fn parse(s: &str) -> Option<FileKind> { FileKind::ALL.into_iter().find(|k| k.as_str() == s) }
    pub fn as_str(self) -> &'static str { match self { FileKind::Scan => "scan", FileKind::Trajectory => "trajectory", FileKind::TrajectoryAccuracy => "trajectory_accuracy", FileKind::GnssBase => "gnss_base", FileKind::Checkpoints => "checkpoints", FileKind::Targets => "targets" } }
    pub fn max_bytes(self) -> Option<u64> { match self { FileKind::Checkpoints | FileKind::Targets => Some(256 << 20), _ => None } }
}
pub fn validate_stream(_kind: FileKind, file: &str, reader: &mut dyn Read) -> Result<serde_json::Value, FormatError> {
    let n = std::io::copy(reader, &mut std::io::sink()).map_err(|source| FormatError::Io { file: file.into(), source })?;
    Ok(serde_json::json!({ "bytes": n }))
}
