#pragma once
// File-backed registry of per-site artifact versions, shared by any number of server replicas.
//
// Layout under the root:
//   FORMAT                                     "roadcalib-registry <format>"
//   sites/<site_id>/<kind>/<sensor>/v<20 digits>.rca   one immutable version
//   sites/<site_id>/blobs/<sha256 hex>.bin             a large immutable table (content-addressed)
//   trash/<site_id>.<UTC time>.<random>/               a deleted site, as it was
// (PruneSite and PurgeTrash below are the retention: what they remove, and what they never do.)
// (<sensor> is "_" for the site configuration.) A version file is an envelope:
//   "RCAL" | u32 format | u64 payload length | 32-byte SHA-256 of the payload | payload
// with the payload a serialized roadcalib.v1.StoredArtifact. Both are little-endian.
//
// Publishing writes a temp file, fsyncs it, link()s it to the next free version name (link fails
// if another writer took that number: the writer then takes the next one, so no version is ever
// overwritten), removes the temp name and fsyncs the directory. The current version of an
// artifact is its highest version; RestoreVersion republishes an old payload as the newest.
// Every read verifies the magic, the format and the checksum: DATA_LOSS names the file.
// The registry on disk is the only state. LatestVersion remembers each directory's answer with
// its modification time and re-lists when the time differs (a publish links a new name, which
// changes it) or lies within a second of the listing (a second publish in the same timestamp
// tick would not change it), so a stat() replaces a listing on the hot path.
// After linking a version, Publish also sets the site directory's modification time, so one stat()
// of that directory (StampSite) tells a reader whether anything in the site was published since.
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <unordered_map>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "roadcalib/v1/storage.pb.h"

namespace roadcalib::server {

inline constexpr uint32_t kRegistryFormat = 1;

// Every error of the registry's own storage (a failed open, write, fsync or listing: the
// server's problem, never the caller's) carries this payload, so that the service can tell a
// client that the server is up but its storage is not, which no rerun against it mends.
inline constexpr char kStorageErrorPayload[] = "type.roadcalib.dev/registry-storage-error";

// Ids of sites and sensors: [a-z0-9][a-z0-9_-]{0,62}. INVALID_ARGUMENT naming `field` otherwise,
// so no request can name a path outside the registry.
absl::Status ValidateId(absl::string_view id, absl::string_view field);

absl::string_view ArtifactKindName(v1::ArtifactKind kind);  // "intrinsics", "mapper", ...
// Every kind a site holds, in the order GetSite lists them.
inline constexpr v1::ArtifactKind kArtifactKinds[] = {
    v1::ARTIFACT_KIND_SITE,         v1::ARTIFACT_KIND_INTRINSICS, v1::ARTIFACT_KIND_EXTRINSICS,
    v1::ARTIFACT_KIND_GEOREFERENCE, v1::ARTIFACT_KIND_ROAD_MODEL, v1::ARTIFACT_KIND_MAPPER};

// Hex SHA-256 of a message's deterministic serialization (the same bytes for the same content).
std::string DeterministicSha256Hex(const google::protobuf::Message& message);

class Registry {
 public:
  // Opens (and with create, initialises) a registry root. FAILED_PRECONDITION if the root holds a
  // registry of another format.
  static absl::StatusOr<std::unique_ptr<Registry>> Open(const std::string& root, bool create);

  // Publishes `artifact` as the next version of (site, kind, sensor); sets metadata.site_id,
  // ref (with the payload's content digest) and created_at, and returns the stored metadata.
  // With `expected_latest` (0: none yet), only as the version after that one: ABORTED when
  // another writer published since (link() of the name is the compare-and-swap).
  absl::StatusOr<v1::ArtifactMetadata> Publish(const std::string& site_id, v1::ArtifactKind kind,
                                               const std::string& sensor_id,
                                               v1::StoredArtifact artifact,
                                               std::optional<uint64_t> expected_latest = {});

  // NOT_FOUND when absent; DATA_LOSS when the file is corrupt.
  absl::StatusOr<v1::StoredArtifact> Read(const std::string& site_id, v1::ArtifactKind kind,
                                          const std::string& sensor_id, uint64_t version) const;

  // Versions in ascending order (empty when none).
  absl::StatusOr<std::vector<uint64_t>> ListVersions(const std::string& site_id,
                                                     v1::ArtifactKind kind,
                                                     const std::string& sensor_id) const;
  // 0 when there is no version.
  absl::StatusOr<uint64_t> LatestVersion(const std::string& site_id, v1::ArtifactKind kind,
                                         const std::string& sensor_id) const;
  // The highest version's ref (kind, sensor, version and content digest); version 0 when none.
  // Versions are immutable, so each version's ref is read once and remembered.
  absl::StatusOr<v1::ArtifactRef> LatestRef(const std::string& site_id, v1::ArtifactKind kind,
                                            const std::string& sensor_id) const;
  // The highest version, NOT_FOUND when none.
  absl::StatusOr<v1::StoredArtifact> ReadLatest(const std::string& site_id, v1::ArtifactKind kind,
                                                const std::string& sensor_id) const;

  // Sensors with at least one version of `kind`, sorted.
  absl::StatusOr<std::vector<std::string>> ListSensors(const std::string& site_id,
                                                       v1::ArtifactKind kind) const;
  // Site ids greater than `after`, sorted, at most `limit`.
  absl::StatusOr<std::vector<std::string>> ListSites(const std::string& after, size_t limit) const;

  // Moves sites/<site_id> whole to trash/<site_id>.<UTC time>.<random> in one rename (then fsyncs
  // both directories) and returns that name. NOT_FOUND when the site has no directory. Readers
  // that hold its files open or mapped keep them. Publish (but of a site configuration) and
  // PutBlob refuse a site without its configuration directory, so a step still running when its
  // site was deleted fails rather than writing the site back; one racing the rename itself may
  // still leave a directory without a configuration, which lists (with an error) but never serves.
  absl::StatusOr<std::string> DeleteSite(const std::string& site_id);

  // Retention. Versions are immutable and every recalibration adds one of each artifact (a mapper
  // and its pixel table are megabytes), so a registry that keeps everything grows without bound.
  // PruneSite removes a site's old versions and the blobs no kept version names:
  //  - each artifact keeps its newest `keep_versions` readable versions, and every damaged
  //    version newer than the oldest of those (pruning never takes the last intact version an
  //    operator could restore);
  //  - every version a kept version was derived from (ArtifactMetadata.derived_from, followed
  //    through), so a kept artifact's provenance stays readable;
  //  - every blob a kept mapper version names, and every blob younger than `min_blob_age` (a
  //    TrainMapper writes its table before it publishes the version that names it; PutBlob of
  //    bytes already stored, and TouchBlob, renew that age). No blob is removed while a kept
  //    mapper version cannot be read (its table is unknown): `blobs_kept_reason` says why.
  //  A mapper version whose table is missing or damaged cannot locate: it counts as damaged.
  //  The site is listed twice, the second time just before anything is removed, so a version
  //  published meanwhile stays with what it came from. One published after that (a TrainMapper
  //  or a RestoreVersion finishing during the removal) may still name an input version the prune
  //  removed. Only an input that is not current can be removed, so such an artifact is stale (as
  //  GetSite says) and serves as before: a mapper holds what it was built from.
  // The current version of an artifact is never removed, nor anything that is not a regular
  // file. A site deleted or replaced (DeleteSite, then PutSite of the id) during the prune stops
  // it: ABORTED before anything is removed, or, during the removal, in the report's `stopped`
  // with what was removed until then. Readers holding a removed version or blob open or mapped
  // keep it. With dry_run nothing is removed and the report says what would be.
  struct PruneOptions {
    uint32_t keep_versions = 10;
    absl::Duration min_blob_age = absl::Hours(1);
    bool dry_run = false;
    absl::Status Validate() const;
  };
  struct PruneReport {
    std::vector<v1::ArtifactRef> removed_versions;  // in kind, sensor, version order
    uint64_t kept_versions = 0;                     // version files that stay
    std::vector<std::string> removed_blobs;  // SHA-256 hex
    uint64_t freed_bytes = 0;
    std::string blobs_kept_reason;
    // Not OK when the prune stopped part way (the site deleted or replaced meanwhile: ABORTED; a
    // file that would not go): what the report lists was removed all the same.
    absl::Status stopped;
  };
  absl::StatusOr<PruneReport> PruneSite(const std::string& site_id, const PruneOptions& options);

  // Renews a blob's age for PruneSite (a step about to publish a version that names a blob it did
  // not write). Best effort: a blob that is gone is not an error here.
  void TouchBlob(const std::string& site_id, const std::string& sha256_hex) const;
  // After publishing a version that names a blob: puts `bytes` (the blob's) back if a prune
  // removed the file between the writer's PutBlob or TouchBlob and its publish.
  absl::Status EnsureBlob(const std::string& site_id, const std::string& sha256_hex,
                          absl::string_view bytes);

  // Deleted sites in trash/ (DeleteSite's entries: <site_id>.<UTC time>.<random>). PurgeTrash
  // removes those deleted before `deleted_before` whose site `may_purge` allows; an entry that
  // is not DeleteSite's (a file, a link, a directory named otherwise or nested deeper than a
  // site's history) is never touched. Each
  // entry is first renamed to .purging-<name> (so two replicas never purge the same one) and then
  // removed with everything in it; a purge cut short leaves a .purging- directory that a purge an
  // hour later finishes (not sooner: it may be another replica's, still running).
  struct TrashEntry {
    std::string name;
    std::string site_id;
    absl::Time deleted_at;
    uint64_t bytes = 0;
  };
  struct PurgeReport {
    std::vector<TrashEntry> removed;
    std::vector<TrashEntry> kept;  // deleted too recently
    uint64_t freed_bytes = 0;
    std::vector<std::string> errors;  // entries that could not be removed (the others were)
  };
  absl::StatusOr<PurgeReport> PurgeTrash(absl::Time deleted_before,
                                         const std::function<bool(const std::string&)>& may_purge,
                                         bool dry_run);
  // DeleteSite's entries whose site `may_see` allows, newest first, with their sizes.
  absl::StatusOr<std::vector<TrashEntry>> ListTrash(
      const std::function<bool(const std::string&)>& may_see) const;
  // DeleteSite's undo: moves trash/<trash_name> back to sites/<its site id> in one rename and
  // returns the id. INVALID_ARGUMENT for a name that is not DeleteSite's, NOT_FOUND for one not
  // in the trash, FAILED_PRECONDITION for an entry without a site configuration or whose
  // configuration names another site (renamed by hand), ALREADY_EXISTS
  // when a site of that id was created since (never replaced).
  absl::StatusOr<std::string> UndeleteSite(const std::string& trash_name);

  // UNAVAILABLE (a storage error) once the root no longer holds a registry: its FORMAT file is
  // gone (the volume unmounted under the server, the directory moved). The writes check it before
  // they create anything, so nothing is written to a bare mount point; the service checks it
  // before every call, so that no read answers NOT_FOUND for a registry that is not there.
  absl::Status CheckRoot() const;

  // Blobs: raw bytes that readers memory-map (a mapper's pixel table), named by their SHA-256 and
  // referenced by the artifact that uses them. Written (temp file, fsync, rename, directory
  // fsync) before that artifact is published, so a listed version never names a missing blob;
  // writing the same bytes twice is a no-op when the stored copy still holds them, and
  // replaces it (rename over, never in place: mappings keep the old file) when it does not.
  // Returns the hex SHA-256.
  absl::StatusOr<std::string> PutBlob(const std::string& site_id, absl::string_view bytes);
  // A read-only shared mapping of a blob (page-cache pages shared by every process mapping it),
  // its checksum verified once here: DATA_LOSS naming the file when it does not match.
  // The registry never changes a blob's file, but a file truncated by hand while mapped would
  // make every read past its new end raise SIGBUS and kill the whole server. The first mapping
  // installs a SIGBUS handler that, for a read inside a mapped blob, maps a zero page there
  // instead and marks the blob damaged (any other SIGBUS still ends the process as before).
  // Whoever reads a blob checks damaged() after reading, and discards what it read if it is set.
  // (A file rewritten in place without shrinking is not detected here; a new mapping's checksum
  // is.)
  struct MappedBlob {
    const uint8_t* data = nullptr;
    size_t size = 0;
    std::string path;
    // Unmaps the pages from this process's memory (its RSS) without changing the mapping: the
    // next read of a page maps it again from the page cache, or from the file.
    void DropResidentPages() const;
    // True once a read hit a page the file no longer holds (it was truncated under the mapping).
    bool damaged() const;
    ~MappedBlob();
    // The SIGBUS handler's slot for this mapping; -1: none free (65536 mappings at once, above
    // Linux's default vm.max_map_count), and the mapping is not guarded.
    int guard_slot = -1;
  };
  absl::StatusOr<std::shared_ptr<const MappedBlob>> MapBlob(const std::string& site_id,
                                                            const std::string& sha256_hex) const;

  // What one stat() of sites/<site_id> says about everything published in the site: Publish sets
  // the directory's modification time after it links a version, and DeleteSite moves the
  // directory away. Two equal stamps mean nothing was published between them when the first is
  // `settled`: taken more than a second after that time, so that a second publish in the same
  // timestamp tick could not leave it unchanged. nullopt when the id is not valid or the
  // directory cannot be stat()ed. What does not move it: a version linked by hand, by a writer
  // that died between its link and the stamp, that may not set the directory's times (another
  // owner) or that predates the stamp (a replica not yet upgraded); and a reader may not see it
  // move at once where the filesystem caches attributes (NFS) or timestamps are coarser than a
  // second, or where the writer's clock runs a second behind the reader's. Readers that cache by
  // it should let their copies expire.
  struct SiteStamp {
    uint64_t device = 0;
    uint64_t inode = 0;
    int64_t mtime_ns = 0;
    bool settled = false;
    bool operator==(const SiteStamp& o) const {
      return device == o.device && inode == o.inode && mtime_ns == o.mtime_ns;
    }
  };
  std::optional<SiteStamp> StampSite(const std::string& site_id) const;

  const std::string& root() const { return root_; }

  // The envelope codec, exposed for tests and tools.
  static std::string Encode(const v1::StoredArtifact& artifact);
  static absl::StatusOr<v1::StoredArtifact> Decode(absl::string_view bytes, absl::string_view name);

 private:
  explicit Registry(std::string root) : root_(std::move(root)) {}
  // NOT_FOUND unless sites/<site_id>/site/_ exists.
  absl::Status RequireSiteDirectory(const std::string& site_id) const;
  struct LatestEntry {
    int64_t mtime_ns = 0;
    uint64_t version = 0;
  };
  mutable std::mutex latest_mu_;
  mutable std::unordered_map<std::string, LatestEntry> latest_;  // trusted listings, by directory
  mutable std::mutex refs_mu_;
  mutable std::unordered_map<std::string, v1::ArtifactRef> refs_;  // by version file path
  std::string SiteDir(const std::string& site_id) const { return root_ + "/sites/" + site_id; }
  std::string BlobPath(const std::string& site_id, const std::string& sha256_hex) const {
    return SiteDir(site_id) + "/blobs/" + sha256_hex + ".bin";
  }
  std::string SensorDir(const std::string& site_id, v1::ArtifactKind kind,
                        const std::string& sensor_id) const;

  std::string root_;
};

}  // namespace roadcalib::server
