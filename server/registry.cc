#include "server/registry.h"

#include <dirent.h>
#include <fcntl.h>
#include <openssl/sha.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <map>
#include <mutex>
#include <optional>
#include <random>
#include <set>
#include <tuple>

#include "absl/cleanup/cleanup.h"
#include "absl/strings/ascii.h"
#include "absl/strings/cord.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/time/civil_time.h"
#include "absl/time/clock.h"
#include "absl/time/time.h"
#include "google/protobuf/io/coded_stream.h"
#include "google/protobuf/io/zero_copy_stream_impl_lite.h"

namespace roadcalib::server {
namespace {

constexpr char kMagic[4] = {'R', 'C', 'A', 'L'};
constexpr size_t kHeaderSize = 4 + 4 + 8 + 32;
constexpr char kSiteSensor[] = "_";

absl::Status ErrnoStatus(absl::string_view what, const std::string& path) {
  const int err = errno;
  const std::string msg = absl::StrCat("registry: ", what, " ", path, ": ", std::strerror(err));
  // These are the server's own storage failures, never the caller's: NOT_FOUND is kept for
  // "no such file" (which Read/ListDir turn into their own messages), everything else is the
  // server's problem (a full disk is RESOURCE_EXHAUSTED, an unmounted or unreadable registry is
  // UNAVAILABLE, so that clients retry elsewhere).
  absl::Status s;
  if (err == ENOENT) {
    s = absl::NotFoundError(msg);
  } else if (err == ENOSPC || err == EDQUOT || err == EFBIG) {  // EFBIG: a file-size limit
    s = absl::ResourceExhaustedError(msg);
  } else if (err == EACCES || err == EPERM || err == EIO || err == ESTALE || err == EROFS) {
    s = absl::UnavailableError(msg);
  } else {
    s = absl::InternalError(msg);
  }
  // A missing file or directory is the callers' to explain (a site deleted meanwhile): only the
  // others are the storage's own failures.
  if (err != ENOENT) s.SetPayload(kStorageErrorPayload, absl::Cord(std::strerror(err)));
  return s;
}

void PutLe(std::string* out, uint64_t value, int bytes) {
  for (int i = 0; i < bytes; ++i) out->push_back(static_cast<char>((value >> (8 * i)) & 0xff));
}
uint64_t GetLe(absl::string_view in, size_t offset, int bytes) {
  uint64_t v = 0;
  for (int i = 0; i < bytes; ++i) {
    v |= static_cast<uint64_t>(static_cast<unsigned char>(in[offset + i])) << (8 * i);
  }
  return v;
}

std::string Sha256(absl::string_view data) {
  unsigned char digest[SHA256_DIGEST_LENGTH];
  SHA256(reinterpret_cast<const unsigned char*>(data.data()), data.size(), digest);
  return std::string(reinterpret_cast<char*>(digest), sizeof(digest));
}

std::string Hex(absl::string_view raw) {
  static const char* kDigits = "0123456789abcdef";
  std::string out;
  for (unsigned char c : raw) {
    out += kDigits[c >> 4];
    out += kDigits[c & 15];
  }
  return out;
}

absl::Status FsyncPath(const std::string& path, bool directory);

int64_t MtimeNs(const struct stat& st) {
  return static_cast<int64_t>(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec;
}

// A directory's modification time is settled when it lies more than a second in the past: a
// change in the same timestamp tick as the last one would leave it where it is, a later one moves
// it.
bool Settled(int64_t mtime_ns) {
  timespec now;
  ::clock_gettime(CLOCK_REALTIME, &now);
  const int64_t now_ns = static_cast<int64_t>(now.tv_sec) * 1000000000 + now.tv_nsec;
  return now_ns - mtime_ns > 1000000000;
}

absl::Status MkdirP(const std::string& path) {
  std::string partial;
  for (size_t i = 0; i <= path.size(); ++i) {
    if (i == path.size() || path[i] == '/') {
      partial = path.substr(0, i);
      if (partial.empty()) continue;
      if (::mkdir(partial.c_str(), 0755) == 0) {
        // A new directory entry is durable only once its parent is synced.
        const std::string parent = partial.substr(0, partial.find_last_of('/'));
        if (absl::Status s = FsyncPath(parent.empty() ? "/" : parent, true); !s.ok()) return s;
      } else if (errno != EEXIST) {
        return ErrnoStatus("cannot create directory", partial);
      }
    }
  }
  return absl::OkStatus();
}

absl::Status FsyncPath(const std::string& path, bool directory) {
  const int fd = ::open(path.c_str(), directory ? (O_RDONLY | O_DIRECTORY) : O_RDONLY);
  if (fd < 0) return ErrnoStatus("cannot open", path);
  const int rc = ::fsync(fd);
  ::close(fd);
  if (rc != 0) return ErrnoStatus("fsync failed on", path);
  return absl::OkStatus();
}

absl::Status WriteFileSynced(const std::string& path, absl::string_view data) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644);
  if (fd < 0) return ErrnoStatus("cannot create", path);
  size_t written = 0;
  while (written < data.size()) {
    const ssize_t n = ::write(fd, data.data() + written, data.size() - written);
    if (n < 0) {
      if (errno == EINTR) continue;
      absl::Status s = ErrnoStatus("write failed on", path);
      ::close(fd);
      ::unlink(path.c_str());
      return s;
    }
    written += static_cast<size_t>(n);
  }
  if (::fsync(fd) != 0) {
    absl::Status s = ErrnoStatus("fsync failed on", path);
    ::close(fd);
    ::unlink(path.c_str());
    return s;
  }
  ::close(fd);
  return absl::OkStatus();
}

// A registry file opened for reading: a regular file, not followed through a symbolic link.
// O_NONBLOCK so that a FIFO put in a file's place does not block the opening thread (a gRPC
// thread: every call then waited); a regular file ignores it. `size`, when given, gets its size.
absl::StatusOr<int> OpenRegularFile(const std::string& path, off_t* size = nullptr) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NOFOLLOW | O_NONBLOCK);
  if (fd < 0) {
    if (errno == ELOOP) {
      return absl::DataLossError(absl::StrCat(
          path, ": is a symbolic link; the registry holds regular files only and follows none"));
    }
    return ErrnoStatus("cannot open", path);
  }
  struct stat st;
  if (::fstat(fd, &st) != 0) {
    absl::Status s = ErrnoStatus("cannot stat", path);
    ::close(fd);
    return s;
  }
  if (!S_ISREG(st.st_mode)) {
    ::close(fd);
    return absl::DataLossError(absl::StrCat(
        path, ": is not a regular file (a FIFO, a device or a directory in a file's place)"));
  }
  // Reads block as usual again (some network filesystems honour O_NONBLOCK on files).
  if (const int flags = ::fcntl(fd, F_GETFL); flags >= 0) ::fcntl(fd, F_SETFL, flags & ~O_NONBLOCK);
  if (size != nullptr) *size = st.st_size;
  return fd;
}

absl::StatusOr<std::string> ReadFile(const std::string& path) {
  absl::StatusOr<int> opened = OpenRegularFile(path);
  if (!opened.ok()) return opened.status();
  const int fd = *opened;
  std::string data;
  char buf[1 << 16];
  while (true) {
    const ssize_t n = ::read(fd, buf, sizeof(buf));
    if (n < 0) {
      if (errno == EINTR) continue;
      absl::Status s = ErrnoStatus("read failed on", path);
      ::close(fd);
      return s;
    }
    if (n == 0) break;
    data.append(buf, static_cast<size_t>(n));
  }
  ::close(fd);
  return data;
}

// Directory entries (names only), NOT_FOUND-free: a missing directory is empty. With
// regular_files_only, only regular files (not a directory or link an operator named like one).
absl::StatusOr<std::vector<std::string>> ListDir(const std::string& path,
                                                 bool regular_files_only = false) {
  std::vector<std::string> names;
  DIR* dir = ::opendir(path.c_str());
  if (dir == nullptr) {
    if (errno == ENOENT) return names;
    return ErrnoStatus("cannot list", path);
  }
  while (dirent* e = ::readdir(dir)) {
    if (e->d_name[0] == '.') continue;
    if (regular_files_only && e->d_type != DT_REG) {
      struct stat st;
      if (e->d_type != DT_UNKNOWN || ::lstat((path + "/" + e->d_name).c_str(), &st) != 0 ||
          !S_ISREG(st.st_mode)) {
        continue;
      }
    }
    names.emplace_back(e->d_name);
  }
  ::closedir(dir);
  return names;
}

// Removes temp files a crashed writer left behind (older than an hour, so that a publish in
// progress on another replica is never touched). Best effort.
void SweepTempFiles(const std::string& dir, int depth = 0) {
  DIR* d = ::opendir(dir.c_str());
  if (d == nullptr) return;
  const time_t cutoff = ::time(nullptr) - 3600;
  while (dirent* e = ::readdir(d)) {
    const std::string name = e->d_name;
    if (name == "." || name == "..") continue;
    const std::string path = dir + "/" + name;
    struct stat st;
    if (::lstat(path.c_str(), &st) != 0) continue;
    if (S_ISDIR(st.st_mode) && depth < 3) {
      SweepTempFiles(path, depth + 1);
    } else if (S_ISREG(st.st_mode) && name.rfind(".tmp-", 0) == 0 && st.st_mtime < cutoff) {
      ::unlink(path.c_str());
    }
  }
  ::closedir(d);
}

std::string VersionFileName(uint64_t version) { return absl::StrFormat("v%020u.rca", version); }

std::optional<uint64_t> ParseVersionFileName(const std::string& name) {
  if (name.size() != 25 || name[0] != 'v' || name.substr(21) != ".rca") return std::nullopt;
  uint64_t v = 0;
  for (int i = 1; i < 21; ++i) {
    if (name[i] < '0' || name[i] > '9') return std::nullopt;
    v = v * 10 + static_cast<uint64_t>(name[i] - '0');
  }
  return v;
}

}  // namespace

absl::Status ValidateId(absl::string_view id, absl::string_view field) {
  if (id.empty()) return absl::InvalidArgumentError(absl::StrCat(field, ": must not be empty"));
  if (id.size() > 63) {
    return absl::InvalidArgumentError(absl::StrCat(field, ": longer than 63 characters"));
  }
  auto ok_first = [](char c) { return (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9'); };
  auto ok_rest = [&](char c) { return ok_first(c) || c == '_' || c == '-'; };
  if (!ok_first(id[0]) || !std::all_of(id.begin() + 1, id.end(), ok_rest)) {
    return absl::InvalidArgumentError(absl::StrCat(
        field, ": '", id.substr(0, 64), "' is not a valid id ([a-z0-9][a-z0-9_-]{0,62})"));
  }
  return absl::OkStatus();
}

absl::string_view ArtifactKindName(v1::ArtifactKind kind) {
  switch (kind) {
    case v1::ARTIFACT_KIND_SITE:
      return "site";
    case v1::ARTIFACT_KIND_INTRINSICS:
      return "intrinsics";
    case v1::ARTIFACT_KIND_EXTRINSICS:
      return "extrinsics";
    case v1::ARTIFACT_KIND_GEOREFERENCE:
      return "georeference";
    case v1::ARTIFACT_KIND_ROAD_MODEL:
      return "road_model";
    case v1::ARTIFACT_KIND_MAPPER:
      return "mapper";
    default:
      return "";
  }
}

absl::StatusOr<std::unique_ptr<Registry>> Registry::Open(const std::string& root, bool create) {
  if (root.empty()) return absl::InvalidArgumentError("registry root must not be empty");
  const std::string format_path = root + "/FORMAT";
  const std::string expected = absl::StrCat("roadcalib-registry ", kRegistryFormat, "\n");
  absl::StatusOr<std::string> format = ReadFile(format_path);
  if (!format.ok()) {
    if (!absl::IsNotFound(format.status()) || !create) {
      return absl::FailedPreconditionError(
          absl::StrCat("no registry at ", root, " (", format.status().message(), ")"));
    }
    // A new registry only in an empty directory (or a fresh volume's lost+found, or what a
    // replica starting beside this one has begun or finished): a --registry that names some other
    // directory (/var/lib for /var/lib/roadcalib) is refused rather than filled with a registry.
    std::vector<std::string> foreign;
    std::error_code ec;
    for (const auto& e : std::filesystem::directory_iterator(root, ec)) {
      const std::string name = e.path().filename().string();
      // FORMAT: a replica beside this one finished meanwhile (and writes what this one would).
      if (name == "sites" || name == "FORMAT" || name == "lost+found" ||
          absl::StartsWith(name, ".FORMAT.tmp-")) {
        continue;
      }
      foreign.push_back(name);
    }
    if (!foreign.empty()) {
      std::sort(foreign.begin(), foreign.end());
      const size_t shown = std::min<size_t>(foreign.size(), 5);
      return absl::FailedPreconditionError(absl::StrCat(
          "no registry at ", root, ", and it is not empty (", foreign.size(),
          " entries: ", absl::StrJoin(foreign.begin(), foreign.begin() + shown, ", "),
          foreign.size() > shown ? ", ..." : "",
          "): a new registry is made only in an empty directory; name the registry's own "
          "directory, or an empty or new one"));
    }
    if (absl::Status s = MkdirP(root + "/sites"); !s.ok()) return s;
    // Written via a temp name so that a racing replica never reads a half-written FORMAT.
    // A random suffix: replicas in containers all run as pid 1.
    std::mt19937_64 rng(std::random_device{}());
    const std::string tmp = absl::StrFormat("%s/.FORMAT.tmp-%016x", root, rng());
    if (absl::Status s = WriteFileSynced(tmp, expected); !s.ok()) return s;
    if (::rename(tmp.c_str(), format_path.c_str()) != 0) {
      return ErrnoStatus("cannot rename", tmp);
    }
    if (absl::Status s = FsyncPath(root, true); !s.ok()) return s;
    format = expected;
  }
  if (*format != expected) {
    return absl::FailedPreconditionError(
        absl::StrCat("registry at ", root, " has format '", absl::StripAsciiWhitespace(*format),
                     "', this server reads '", absl::StripAsciiWhitespace(expected), "'"));
  }
  SweepTempFiles(root + "/sites");
  return std::unique_ptr<Registry>(new Registry(root));
}

std::string Registry::SensorDir(const std::string& site_id, v1::ArtifactKind kind,
                                const std::string& sensor_id) const {
  return absl::StrCat(SiteDir(site_id), "/", ArtifactKindName(kind), "/",
                      sensor_id.empty() ? kSiteSensor : sensor_id);
}

std::string Registry::Encode(const v1::StoredArtifact& artifact) {
  std::string payload;
  artifact.SerializeToString(&payload);
  std::string out;
  out.reserve(kHeaderSize + payload.size());
  out.append(kMagic, 4);
  PutLe(&out, kRegistryFormat, 4);
  PutLe(&out, payload.size(), 8);
  out += Sha256(payload);
  out += payload;
  return out;
}

absl::StatusOr<v1::StoredArtifact> Registry::Decode(absl::string_view bytes,
                                                    absl::string_view name) {
  if (bytes.size() < kHeaderSize || std::memcmp(bytes.data(), kMagic, 4) != 0) {
    return absl::DataLossError(absl::StrCat(name, ": not a roadcalib artifact (bad header)"));
  }
  const uint64_t format = GetLe(bytes, 4, 4);
  if (format != kRegistryFormat) {
    return absl::DataLossError(
        absl::StrCat(name, ": artifact format ", format, ", this server reads ", kRegistryFormat));
  }
  const uint64_t length = GetLe(bytes, 8, 8);
  if (length != bytes.size() - kHeaderSize) {
    return absl::DataLossError(absl::StrCat(name, ": truncated (header says ", length,
                                            " payload bytes, file has ", bytes.size() - kHeaderSize,
                                            ")"));
  }
  const absl::string_view payload = bytes.substr(kHeaderSize);
  if (Sha256(payload) != bytes.substr(16, 32)) {
    return absl::DataLossError(absl::StrCat(name, ": checksum mismatch (corrupt artifact)"));
  }
  v1::StoredArtifact artifact;
  if (!artifact.ParseFromArray(payload.data(), static_cast<int>(payload.size()))) {
    return absl::DataLossError(absl::StrCat(name, ": payload does not parse"));
  }
  return artifact;
}

std::string DeterministicSha256Hex(const google::protobuf::Message& message) {
  std::string bytes;
  {
    google::protobuf::io::StringOutputStream raw(&bytes);
    google::protobuf::io::CodedOutputStream coded(&raw);
    coded.SetSerializationDeterministic(true);
    message.SerializeToCodedStream(&coded);
  }
  return Hex(Sha256(bytes));
}

absl::StatusOr<v1::ArtifactMetadata> Registry::Publish(const std::string& site_id,
                                                       v1::ArtifactKind kind,
                                                       const std::string& sensor_id,
                                                       v1::StoredArtifact artifact,
                                                       std::optional<uint64_t> expected_latest) {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  if (!sensor_id.empty()) {
    if (absl::Status s = ValidateId(sensor_id, "sensor_id"); !s.ok()) return s;
  }
  if (ArtifactKindName(kind).empty()) return absl::InvalidArgumentError("unknown artifact kind");
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  // Only a site configuration creates a site: a step still running when its site was deleted
  // must not write the site's directory back (a new site of that id would inherit its artifact).
  struct stat site_st;
  const bool new_site =
      kind == v1::ARTIFACT_KIND_SITE && ::stat(SiteDir(site_id).c_str(), &site_st) != 0;
  if (kind != v1::ARTIFACT_KIND_SITE) {
    if (absl::Status s = RequireSiteDirectory(site_id); !s.ok()) return s;
  }
  const std::string dir = SensorDir(site_id, kind, sensor_id);
  // A new site whose first configuration fails to publish (a full disk) leaves no directories
  // behind, which would list as a site that cannot be read. rmdir() removes only empty ones: a
  // replica creating the same site meanwhile keeps its own.
  bool published = false;
  absl::Cleanup remove_new_site = [&] {
    if (!new_site || published) return;
    for (const std::string& d :
         {dir, SiteDir(site_id) + "/" + std::string(ArtifactKindName(v1::ARTIFACT_KIND_SITE)),
          SiteDir(site_id)}) {
      ::rmdir(d.c_str());
    }
  };
  if (absl::Status s = MkdirP(dir); !s.ok()) return s;

  absl::StatusOr<uint64_t> latest = LatestVersion(site_id, kind, sensor_id);
  if (!latest.ok()) return latest.status();
  // `now`: a version another writer published after expected_latest (the latest, or the one it
  // took under this writer's feet).
  auto changed_meanwhile = [&](uint64_t now) {
    return absl::AbortedError(absl::StrCat(
        ArtifactKindName(kind), " of site '", site_id, "' changed since version ", *expected_latest,
        " (another writer published version ", now, "): read it again and retry"));
  };
  if (expected_latest && *latest != *expected_latest) return changed_meanwhile(*latest);

  thread_local std::mt19937_64 rng(std::random_device{}());
  const std::string tmp = absl::StrFormat("%s/.tmp-%d-%016x", dir, ::getpid(), rng());
  v1::ArtifactMetadata* meta = artifact.mutable_metadata();
  meta->set_site_id(site_id);
  meta->mutable_ref()->set_kind(kind);
  meta->mutable_ref()->set_sensor_id(sensor_id);
  const absl::Time now = absl::Now();
  meta->mutable_created_at()->set_seconds(absl::ToUnixSeconds(now));
  meta->mutable_created_at()->set_nanos(static_cast<int32_t>(
      absl::ToInt64Nanoseconds(now - absl::FromUnixSeconds(absl::ToUnixSeconds(now)))));

  {
    // The payload without its metadata, taken out for the while rather than copying a mapper or
    // road model whole.
    v1::ArtifactMetadata saved;
    saved.Swap(artifact.mutable_metadata());
    artifact.clear_metadata();
    const std::string digest = DeterministicSha256Hex(artifact);
    artifact.mutable_metadata()->Swap(&saved);
    meta = artifact.mutable_metadata();
    meta->mutable_ref()->set_content_sha256(digest);
  }

  // Another replica may take the number we computed: link() then fails with EEXIST and we take
  // the next one. The version number is part of the payload, so the file is re-encoded each try.
  uint64_t version = *latest + 1;
  for (int attempt = 0; attempt < 1000; ++attempt, ++version) {
    meta->mutable_ref()->set_version(version);
    if (absl::Status s = WriteFileSynced(tmp, Encode(artifact)); !s.ok()) return s;
    const std::string final_path = dir + "/" + VersionFileName(version);
    const int rc = ::link(tmp.c_str(), final_path.c_str());
    const int link_errno = errno;
    ::unlink(tmp.c_str());
    if (rc == 0) {
      // The stamp first: the version is visible from here on, whether the fsync below succeeds
      // or not. Not an error when it fails (readers that cache the site by its stamp let their
      // copies expire within a second).
      (void)::utimensat(AT_FDCWD, SiteDir(site_id).c_str(), nullptr, 0);
      published = true;
      if (absl::Status s = FsyncPath(dir, true); !s.ok()) return s;
      return *meta;
    }
    if (link_errno != EEXIST) {
      errno = link_errno;
      return ErrnoStatus("cannot publish", final_path);
    }
    if (expected_latest) return changed_meanwhile(version);
  }
  return absl::AbortedError(absl::StrCat("could not allocate a version in ", dir));
}

absl::StatusOr<v1::StoredArtifact> Registry::Read(const std::string& site_id, v1::ArtifactKind kind,
                                                  const std::string& sensor_id,
                                                  uint64_t version) const {
  const std::string rel =
      absl::StrCat("sites/", site_id, "/", ArtifactKindName(kind), "/",
                   sensor_id.empty() ? kSiteSensor : sensor_id, "/", VersionFileName(version));
  absl::StatusOr<std::string> bytes = ReadFile(root_ + "/" + rel);
  if (!bytes.ok()) {
    if (absl::IsNotFound(bytes.status())) {
      return absl::NotFoundError(absl::StrCat(ArtifactKindName(kind), " version ", version,
                                              sensor_id.empty() ? "" : " of '" + sensor_id + "'",
                                              " not found in site '", site_id, "'"));
    }
    return bytes.status();
  }
  absl::StatusOr<v1::StoredArtifact> artifact = Decode(*bytes, absl::StrCat("artifact ", rel));
  if (!artifact.ok()) return artifact.status();
  const v1::ArtifactRef& ref = artifact->metadata().ref();
  if (ref.kind() != kind || ref.version() != version || ref.sensor_id() != sensor_id ||
      artifact->metadata().site_id() != site_id) {
    return absl::DataLossError(
        absl::StrCat("artifact ", rel, ": its metadata names another artifact"));
  }
  return artifact;
}

absl::StatusOr<std::vector<uint64_t>> Registry::ListVersions(const std::string& site_id,
                                                             v1::ArtifactKind kind,
                                                             const std::string& sensor_id) const {
  // A directory named like a version is not one (and would otherwise be "the latest").
  absl::StatusOr<std::vector<std::string>> names =
      ListDir(SensorDir(site_id, kind, sensor_id), /*regular_files_only=*/true);
  if (!names.ok()) return names.status();
  std::vector<uint64_t> versions;
  for (const std::string& name : *names) {
    if (std::optional<uint64_t> v = ParseVersionFileName(name)) versions.push_back(*v);
  }
  std::sort(versions.begin(), versions.end());
  return versions;
}

absl::StatusOr<uint64_t> Registry::LatestVersion(const std::string& site_id, v1::ArtifactKind kind,
                                                 const std::string& sensor_id) const {
  const std::string dir = SensorDir(site_id, kind, sensor_id);
  struct stat st;
  int64_t mtime_ns = -1;
  if (::stat(dir.c_str(), &st) == 0) {
    mtime_ns = MtimeNs(st);
    std::lock_guard<std::mutex> lock(latest_mu_);
    if (auto it = latest_.find(dir); it != latest_.end() && it->second.mtime_ns == mtime_ns) {
      return it->second.version;
    }
  }
  absl::StatusOr<std::vector<uint64_t>> versions = ListVersions(site_id, kind, sensor_id);
  if (!versions.ok()) return versions.status();
  const uint64_t latest = versions->empty() ? 0 : versions->back();
  // Trusted only when the directory had not changed for a second before the listing.
  if (mtime_ns >= 0 && Settled(mtime_ns)) {
    std::lock_guard<std::mutex> lock(latest_mu_);
    if (latest_.size() > 200000) latest_.clear();  // bounded: ~6 entries a site
    latest_[dir] = {mtime_ns, latest};
  }
  return latest;
}

std::optional<Registry::SiteStamp> Registry::StampSite(const std::string& site_id) const {
  if (!ValidateId(site_id, "site_id").ok()) return std::nullopt;
  struct stat st;
  if (::stat(SiteDir(site_id).c_str(), &st) != 0) return std::nullopt;
  SiteStamp stamp;
  stamp.device = st.st_dev;
  stamp.inode = st.st_ino;
  stamp.mtime_ns = MtimeNs(st);
  stamp.settled = Settled(stamp.mtime_ns);
  return stamp;
}

absl::StatusOr<v1::ArtifactRef> Registry::LatestRef(const std::string& site_id,
                                                    v1::ArtifactKind kind,
                                                    const std::string& sensor_id) const {
  absl::StatusOr<uint64_t> latest = LatestVersion(site_id, kind, sensor_id);
  if (!latest.ok()) return latest.status();
  v1::ArtifactRef ref;
  ref.set_kind(kind);
  ref.set_sensor_id(sensor_id);
  if (*latest == 0) return ref;
  const std::string path = SensorDir(site_id, kind, sensor_id) + "/" + VersionFileName(*latest);
  // Keyed by the file's identity too: a site directory removed by hand and written again reuses
  // the names.
  struct stat st;
  const bool identified = ::stat(path.c_str(), &st) == 0;
  const std::string key = identified ? absl::StrCat(path, "|", st.st_ino, "|", st.st_mtim.tv_sec,
                                                    ".", st.st_mtim.tv_nsec)
                                     : std::string();
  if (identified) {
    std::lock_guard<std::mutex> lock(refs_mu_);
    if (auto it = refs_.find(key); it != refs_.end()) return it->second;
  }
  absl::StatusOr<v1::StoredArtifact> art = Read(site_id, kind, sensor_id, *latest);
  if (!art.ok()) return art.status();
  if (identified) {
    std::lock_guard<std::mutex> lock(refs_mu_);
    // A bound on memory, not a policy: a ref is cheap to read again.
    if (refs_.size() >= 100000) refs_.clear();
    refs_[key] = art->metadata().ref();
  }
  return art->metadata().ref();
}

absl::StatusOr<v1::StoredArtifact> Registry::ReadLatest(const std::string& site_id,
                                                        v1::ArtifactKind kind,
                                                        const std::string& sensor_id) const {
  absl::StatusOr<uint64_t> latest = LatestVersion(site_id, kind, sensor_id);
  if (!latest.ok()) return latest.status();
  if (*latest == 0) {
    return absl::NotFoundError(absl::StrCat("no ", ArtifactKindName(kind),
                                            sensor_id.empty() ? "" : " for '" + sensor_id + "'",
                                            " in site '", site_id, "'"));
  }
  return Read(site_id, kind, sensor_id, *latest);
}

absl::StatusOr<std::vector<std::string>> Registry::ListSensors(const std::string& site_id,
                                                               v1::ArtifactKind kind) const {
  const std::string dir = absl::StrCat(SiteDir(site_id), "/", ArtifactKindName(kind));
  absl::StatusOr<std::vector<std::string>> names = ListDir(dir);
  if (!names.ok()) return names.status();
  // Only what Publish makes: a directory named by a valid id (or the site's "_"). A file or a
  // backup copy an operator left there (cam-1.bak) is not a sensor.
  std::vector<std::string> out;
  for (std::string& n : *names) {
    struct stat st;
    if ((n == kSiteSensor || ValidateId(n, "sensor").ok()) &&
        ::stat((dir + "/" + n).c_str(), &st) == 0 && S_ISDIR(st.st_mode)) {
      out.push_back(std::move(n));
    }
  }
  std::sort(out.begin(), out.end());
  return out;
}

absl::StatusOr<std::vector<std::string>> Registry::ListSites(const std::string& after,
                                                             size_t limit) const {
  absl::StatusOr<std::vector<std::string>> names = ListDir(root_ + "/sites");
  if (!names.ok()) return names.status();
  std::vector<std::string> out;
  for (std::string& n : *names) {
    if (n > after && ValidateId(n, "site").ok()) out.push_back(std::move(n));
  }
  std::sort(out.begin(), out.end());
  if (out.size() > limit) out.resize(limit);
  return out;
}

absl::Status Registry::RequireSiteDirectory(const std::string& site_id) const {
  struct stat st;
  const std::string dir = SensorDir(site_id, v1::ARTIFACT_KIND_SITE, "");
  if (::stat(dir.c_str(), &st) == 0 && S_ISDIR(st.st_mode)) return absl::OkStatus();
  return absl::NotFoundError(absl::StrCat(
      "site '", site_id, "' not found (deleted while this step ran, or never created)"));
}

absl::Status Registry::CheckRoot() const {
  struct stat st;
  const std::string format = root_ + "/FORMAT";
  if (::stat(format.c_str(), &st) == 0 && S_ISREG(st.st_mode)) return absl::OkStatus();
  absl::Status s = absl::UnavailableError(
      absl::StrCat("registry: ", format,
                   " is gone: the registry's volume is no longer mounted there, or its "
                   "directory moved (this server reads and writes nothing until it is back)"));
  s.SetPayload(kStorageErrorPayload, absl::Cord("registry root gone"));
  return s;
}

absl::StatusOr<std::string> Registry::DeleteSite(const std::string& site_id) {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  const std::string trash = root_ + "/trash";
  if (absl::Status s = MkdirP(trash); !s.ok()) return s;
  thread_local std::mt19937_64 rng(std::random_device{}());
  const std::string name = absl::StrCat(
      site_id, ".", absl::FormatTime("%Y%m%dT%H%M%E6SZ", absl::Now(), absl::UTCTimeZone()), ".",
      absl::StrFormat("%08x", static_cast<uint32_t>(rng())));
  const std::string from = SiteDir(site_id);
  if (::rename(from.c_str(), (trash + "/" + name).c_str()) != 0) {
    if (errno == ENOENT) {
      return absl::NotFoundError(absl::StrCat("site '", site_id, "' not found"));
    }
    return ErrnoStatus("cannot move to the trash", from);
  }
  // The rename has happened: a failed fsync may lose it in a crash, but the site is gone now, so
  // the caller is told it succeeded (a retry would only find NOT_FOUND).
  (void)FsyncPath(root_ + "/sites", true);
  (void)FsyncPath(trash, true);
  return name;
}

absl::Status Registry::PruneOptions::Validate() const {
  if (keep_versions < 1) {
    return absl::InvalidArgumentError(
        "keep_versions: must be >= 1 (each artifact keeps at least its current version)");
  }
  if (min_blob_age < absl::ZeroDuration()) {
    return absl::InvalidArgumentError("min_blob_age: must not be negative");
  }
  return absl::OkStatus();
}

namespace {

bool IsSha256Hex(const std::string& s) {
  return s.size() == 64 && std::all_of(s.begin(), s.end(), [](char c) {
           return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f');
         });
}

// A deleted site's tree is site/<kind>/<sensor>/<version> deep; anything much deeper was put in
// the trash by hand, and walking or removing it would cost memory with its depth.
constexpr int kMaxTrashDepth = 8;

// Bytes of the regular files under `path` (symbolic links not followed); nullopt when the tree
// is deeper than kMaxTrashDepth.
std::optional<uint64_t> TreeBytes(const std::string& path) {
  uint64_t bytes = 0;
  std::error_code ec;
  for (auto it = std::filesystem::recursive_directory_iterator(path, ec);
       !ec && it != std::filesystem::recursive_directory_iterator(); it.increment(ec)) {
    if (it.depth() > kMaxTrashDepth) return std::nullopt;
    std::error_code size_ec;
    if (it->is_regular_file(size_ec)) {
      const uintmax_t n = it->file_size(size_ec);
      if (!size_ec) bytes += n;
    }
  }
  return bytes;
}

// DeleteSite's time, "%Y%m%dT%H%M%E6SZ" (absl::ParseTime's %Y would take all eight digits); any
// other form is not DeleteSite's.
std::optional<absl::Time> ParseTrashTime(absl::string_view t) {
  if (t.size() < 16 || t[8] != 'T' || t.back() != 'Z') return std::nullopt;
  auto number = [&](size_t at, size_t n, int* out) {
    return absl::SimpleAtoi(t.substr(at, n), out) &&
           std::all_of(t.begin() + at, t.begin() + at + n, absl::ascii_isdigit);
  };
  int y, mo, d, h, mi, sec;
  if (!number(0, 4, &y) || !number(4, 2, &mo) || !number(6, 2, &d) || !number(9, 2, &h) ||
      !number(11, 2, &mi) || !number(13, 2, &sec)) {
    return std::nullopt;
  }
  const absl::CivilSecond civil(y, mo, d, h, mi, sec);
  if (civil.year() != y || civil.month() != mo || civil.day() != d || civil.hour() != h ||
      civil.minute() != mi || civil.second() != sec) {
    return std::nullopt;  // not a date (month 13, second 61)
  }
  absl::Time time = absl::FromCivil(civil, absl::UTCTimeZone());
  // Microseconds, as DeleteSite writes them.
  const absl::string_view fraction = t.substr(15, t.size() - 16);
  if (fraction.size() != 7 || fraction[0] != '.' ||
      !std::all_of(fraction.begin() + 1, fraction.end(), absl::ascii_isdigit)) {
    return std::nullopt;
  }
  int64_t micros = 0;
  for (size_t i = 1; i < fraction.size(); ++i) micros = micros * 10 + (fraction[i] - '0');
  return time + absl::Microseconds(micros);
}

// DeleteSite's entry name, <site_id>.<%Y%m%dT%H%M%E6SZ>.<8 lower-case hex> (the time holds a '.'
// itself), or nullopt for any other name.
std::optional<Registry::TrashEntry> ParseTrashName(const std::string& name) {
  const size_t first = name.find('.'), last = name.rfind('.');
  if (first == std::string::npos || last <= first) return std::nullopt;
  Registry::TrashEntry e;
  e.name = name;
  e.site_id = name.substr(0, first);
  const std::string random = name.substr(last + 1);
  const std::optional<absl::Time> deleted_at =
      ParseTrashTime(absl::string_view(name).substr(first + 1, last - first - 1));
  auto lower_hex = [](char c) { return absl::ascii_isdigit(c) || (c >= 'a' && c <= 'f'); };
  if (!ValidateId(e.site_id, "site").ok() || random.size() != 8 ||
      !std::all_of(random.begin(), random.end(), lower_hex) || !deleted_at) {
    return std::nullopt;
  }
  e.deleted_at = *deleted_at;
  return e;
}

absl::Status FilesystemStatus(absl::string_view what, const std::string& path,
                              const std::error_code& ec) {
  errno = ec.value();
  return ErrnoStatus(what, path);
}

}  // namespace

absl::StatusOr<Registry::PruneReport> Registry::PruneSite(const std::string& site_id,
                                                          const PruneOptions& options) {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  if (absl::Status s = RequireSiteDirectory(site_id); !s.ok()) return s;
  // The site's directory as it was when the prune began, held open: files are removed relative
  // to it, so that a site deleted and created again under the same id meanwhile never loses a
  // file to this prune (the check below stops it; a removal racing that check lands in the
  // deleted site's directory, never in the new one).
  const int site_fd =
      ::open(SiteDir(site_id).c_str(), O_RDONLY | O_DIRECTORY | O_NOFOLLOW | O_CLOEXEC);
  if (site_fd < 0) return ErrnoStatus("cannot open", SiteDir(site_id));
  absl::Cleanup close_site = [site_fd] { ::close(site_fd); };
  struct stat site_st;
  if (::fstat(site_fd, &site_st) != 0) return ErrnoStatus("cannot stat", SiteDir(site_id));
  auto same_site = [&]() -> absl::Status {
    struct stat now;
    if (::stat(SiteDir(site_id).c_str(), &now) == 0 && now.st_ino == site_st.st_ino &&
        now.st_dev == site_st.st_dev) {
      return absl::OkStatus();
    }
    return absl::AbortedError(
        absl::StrCat("site '", site_id,
                     "' was deleted or replaced while it was pruned: nothing more was removed"));
  };
  using Key = std::tuple<int, std::string, uint64_t>;  // kind, sensor, version
  std::set<Key> kept, candidates, gone;
  std::set<std::string> tables;  // blobs a kept mapper version names
  std::string tables_unknown;    // why not every kept mapper version's table is known
  std::vector<Key> pins;         // versions kept versions were derived from, to follow
  std::map<std::string, bool> table_intact;  // by SHA-256, each read once
  // Reads a version that stays, queueing what it was derived from and noting its table. A mapper
  // whose table is missing or damaged cannot locate, so it counts as damaged too.
  enum class Found { kIntact, kDamaged, kGone };
  auto follow = [&](const Key& k) -> absl::StatusOr<Found> {
    const auto kind = static_cast<v1::ArtifactKind>(std::get<0>(k));
    absl::StatusOr<v1::StoredArtifact> art = Read(site_id, kind, std::get<1>(k), std::get<2>(k));
    if (!art.ok()) {
      if (absl::IsNotFound(art.status())) {  // pruned before, or never there
        gone.insert(k);
        return Found::kGone;
      }
      if (!absl::IsDataLoss(art.status())) return art.status();
      if (kind == v1::ARTIFACT_KIND_MAPPER && tables_unknown.empty()) {
        tables_unknown =
            absl::StrCat("no blob was removed: a kept mapper version cannot be read (",
                         art.status().message(), "), so the table it names is unknown");
      }
      return Found::kDamaged;
    }
    for (const v1::ArtifactRef& ref : art->metadata().derived_from()) {
      if (!ArtifactKindName(ref.kind()).empty() && ref.version() > 0) {
        pins.emplace_back(ref.kind(), ref.sensor_id(), ref.version());
      }
    }
    if (!art->has_mapper() || art->mapper().pixel_table_sha256().empty()) return Found::kIntact;
    const std::string& sha = art->mapper().pixel_table_sha256();
    tables.insert(sha);
    auto [it, first] = table_intact.emplace(sha, false);
    if (first) {
      absl::StatusOr<std::shared_ptr<const MappedBlob>> blob = MapBlob(site_id, sha);
      if (!blob.ok() && !absl::IsDataLoss(blob.status())) return blob.status();
      it->second = blob.ok();
    }
    return it->second ? Found::kIntact : Found::kDamaged;
  };
  auto follow_pins = [&]() -> absl::Status {
    while (!pins.empty()) {
      const Key k = pins.back();
      pins.pop_back();
      if (!kept.insert(k).second) continue;
      candidates.erase(k);
      if (absl::StatusOr<Found> found = follow(k); !found.ok()) return found.status();
    }
    return absl::OkStatus();
  };
  // Lists every version of the site, newest first per artifact. The first pass sorts them into
  // kept and candidates; the second keeps what was published since the first.
  auto scan = [&](bool first_pass) -> absl::Status {
    for (v1::ArtifactKind kind : kArtifactKinds) {
      absl::StatusOr<std::vector<std::string>> sensors = ListSensors(site_id, kind);
      if (!sensors.ok()) return sensors.status();
      for (const std::string& dir_name : *sensors) {
        const std::string sensor = dir_name == kSiteSensor ? "" : dir_name;
        absl::StatusOr<std::vector<uint64_t>> versions = ListVersions(site_id, kind, sensor);
        if (!versions.ok()) return versions.status();
        uint32_t intact = 0;
        for (auto v = versions->rbegin(); v != versions->rend(); ++v) {
          const Key k(kind, sensor, *v);
          if (!first_pass) {
            // Published since the first pass: it stays, and so does what it came from.
            if (kept.count(k) || candidates.count(k)) continue;
          } else if (intact >= options.keep_versions) {
            candidates.insert(k);
            continue;
          }
          kept.insert(k);
          absl::StatusOr<Found> found = follow(k);
          if (!found.ok()) return found.status();
          // A damaged version stays but does not count: the next older one stays too.
          if (*found == Found::kIntact) ++intact;
        }
      }
    }
    return follow_pins();
  };
  if (absl::Status s = scan(true); !s.ok()) return s;
  // Again, just before removing: a step that published meanwhile names its inputs and its table.
  if (absl::Status s = scan(false); !s.ok()) return s;
  if (absl::Status s = same_site(); !s.ok()) return s;

  PruneReport report;
  for (const Key& k : kept) report.kept_versions += gone.count(k) ? 0 : 1;
  // Removes the regular file `name` in the site's directory `rel_dir` ("mapper/cam-1", "blobs"),
  // walked from site_fd without following links (nothing with dry_run): kRemoved with its size,
  // kGone (another pruner took it, or it is not a regular file in the registry's own directories:
  // left alone), or kStop with report.stopped set.
  enum class Removal { kRemoved, kGone, kStop };
  auto remove_file = [&](const std::string& rel_dir, const std::string& name, uint64_t* size) {
    int dir_fd = ::dup(site_fd);
    if (dir_fd < 0) {
      report.stopped = ErrnoStatus("cannot open", SiteDir(site_id));
      return Removal::kStop;
    }
    for (absl::string_view part : absl::StrSplit(rel_dir, '/')) {
      const int next = ::openat(dir_fd, std::string(part).c_str(),
                                O_RDONLY | O_DIRECTORY | O_NOFOLLOW | O_CLOEXEC);
      ::close(dir_fd);
      if (next < 0) return Removal::kGone;  // gone, or a link an operator made
      dir_fd = next;
    }
    absl::Cleanup close_dir = [dir_fd] { ::close(dir_fd); };
    struct stat st;
    if (::fstatat(dir_fd, name.c_str(), &st, AT_SYMLINK_NOFOLLOW) != 0 || !S_ISREG(st.st_mode)) {
      return Removal::kGone;
    }
    *size = static_cast<uint64_t>(st.st_size);
    if (options.dry_run) return Removal::kRemoved;
    if (absl::Status s = same_site(); !s.ok()) {
      report.stopped = s;
      return Removal::kStop;
    }
    if (::unlinkat(dir_fd, name.c_str(), 0) == 0) return Removal::kRemoved;
    if (errno == ENOENT) return Removal::kGone;
    report.stopped =
        ErrnoStatus("cannot remove", absl::StrCat(SiteDir(site_id), "/", rel_dir, "/", name));
    return Removal::kStop;
  };
  std::set<std::string> touched_dirs;
  for (const Key& k : candidates) {
    const auto kind = static_cast<v1::ArtifactKind>(std::get<0>(k));
    const std::string& sensor = std::get<1>(k);
    uint64_t size = 0;
    const Removal removal = remove_file(
        absl::StrCat(ArtifactKindName(kind), "/", sensor.empty() ? kSiteSensor : sensor),
        VersionFileName(std::get<2>(k)), &size);
    if (removal == Removal::kStop) break;
    if (removal == Removal::kGone) continue;
    touched_dirs.insert(SensorDir(site_id, kind, sensor));
    v1::ArtifactRef ref;
    ref.set_kind(kind);
    ref.set_sensor_id(sensor);
    ref.set_version(std::get<2>(k));
    report.removed_versions.push_back(std::move(ref));
    report.freed_bytes += size;
  }
  if (!options.dry_run) {
    for (const std::string& dir : touched_dirs) (void)FsyncPath(dir, true);
  }
  if (!report.stopped.ok()) return report;

  if (!tables_unknown.empty()) {
    report.blobs_kept_reason = tables_unknown;
    return report;
  }
  // A blob is removed only when no version named it at the second pass and it has not been put
  // or touched for min_blob_age: a step that publishes after that pass renewed its table's age
  // before it read it (PutBlob, TouchBlob), and puts it back if it went meanwhile (EnsureBlob).
  const std::string blob_dir = SiteDir(site_id) + "/blobs";
  struct stat blob_dir_st;
  if (::lstat(blob_dir.c_str(), &blob_dir_st) != 0 || !S_ISDIR(blob_dir_st.st_mode)) {
    return report;  // none, or a link an operator made: not the registry's to prune
  }
  absl::StatusOr<std::vector<std::string>> blobs = ListDir(blob_dir, /*regular_files_only=*/true);
  if (!blobs.ok()) return blobs.status();
  for (const std::string& name : *blobs) {
    if (!absl::EndsWith(name, ".bin")) continue;
    const std::string sha = name.substr(0, name.size() - 4);
    if (!IsSha256Hex(sha) || tables.count(sha)) continue;
    const std::string path = blob_dir + "/" + name;
    struct stat st;
    if (::lstat(path.c_str(), &st) != 0 || !S_ISREG(st.st_mode)) continue;
    if (absl::FromUnixNanos(MtimeNs(st)) > absl::Now() - options.min_blob_age) continue;
    uint64_t size = 0;
    const Removal removal = remove_file("blobs", name, &size);
    if (removal == Removal::kStop) break;
    if (removal == Removal::kGone) continue;
    report.removed_blobs.push_back(sha);
    report.freed_bytes += size;
  }
  if (!options.dry_run && !report.removed_blobs.empty()) (void)FsyncPath(blob_dir, true);
  return report;
}

absl::Status Registry::EnsureBlob(const std::string& site_id, const std::string& sha256_hex,
                                  absl::string_view bytes) {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  if (!IsSha256Hex(sha256_hex)) return absl::InvalidArgumentError("blob: not a SHA-256");
  struct stat st;
  const std::string path = BlobPath(site_id, sha256_hex);
  if (::stat(path.c_str(), &st) == 0) return absl::OkStatus();
  if (Hex(Sha256(bytes)) != sha256_hex) {
    return absl::InternalError("blob: the bytes to put back are another blob's");
  }
  absl::StatusOr<std::string> put = PutBlob(site_id, bytes);
  return put.ok() ? absl::OkStatus() : put.status();
}

void Registry::TouchBlob(const std::string& site_id, const std::string& sha256_hex) const {
  if (!ValidateId(site_id, "site_id").ok() || !IsSha256Hex(sha256_hex)) return;
  const std::string path = BlobPath(site_id, sha256_hex);
  (void)::utimensat(AT_FDCWD, path.c_str(), nullptr, 0);
}

absl::StatusOr<Registry::PurgeReport> Registry::PurgeTrash(
    absl::Time deleted_before, const std::function<bool(const std::string&)>& may_purge,
    bool dry_run) {
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  const std::string dir = root_ + "/trash";
  constexpr absl::string_view kPurging = ".purging-";
  PurgeReport report;
  std::vector<std::string> names;
  {
    std::error_code ec;
    std::filesystem::directory_iterator it(dir, ec);
    if (ec) {
      if (ec == std::errc::no_such_file_or_directory) return report;
      return FilesystemStatus("cannot list", dir, ec);
    }
    for (; !ec && it != std::filesystem::directory_iterator(); it.increment(ec)) {
      names.push_back(it->path().filename().string());
    }
    if (ec) return FilesystemStatus("cannot list", dir, ec);
  }
  std::sort(names.begin(), names.end());
  bool changed = false;
  for (const std::string& name : names) {
    const bool unfinished = absl::StartsWith(name, kPurging);
    std::optional<TrashEntry> parsed =
        ParseTrashName(unfinished ? name.substr(kPurging.size()) : name);
    if (!parsed || !may_purge(parsed->site_id)) continue;
    TrashEntry e = *std::move(parsed);
    const std::string path = dir + "/" + name;
    // Only DeleteSite's directories: not a file or a link an operator named like one.
    struct stat st;
    if (::lstat(path.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) continue;
    // Another replica's purge in progress is its own; one that has not moved for an hour was cut
    // short (its replica stopped), and is finished here. Its entry was due already.
    if (unfinished && absl::FromUnixNanos(MtimeNs(st)) > absl::Now() - absl::Hours(1)) continue;
    const std::optional<uint64_t> bytes = TreeBytes(path);
    if (!bytes) continue;  // not DeleteSite's
    e.bytes = *bytes;
    if (!unfinished && e.deleted_at >= deleted_before) {
      report.kept.push_back(std::move(e));
      continue;
    }
    if (!dry_run) {
      std::string claimed = path;
      if (!unfinished) {
        // The claim: of two replicas purging at once, one renames the entry and the other sees
        // it gone.
        claimed = absl::StrCat(dir, "/", kPurging, name);
        if (::rename(path.c_str(), claimed.c_str()) != 0) {
          if (errno == ENOENT) continue;
          report.errors.push_back(
              std::string(ErrnoStatus("cannot claim for purging", path).message()));
          continue;
        }
        // The claim's time: a rename keeps the directory's own (the site's last publish), and
        // another replica takes a .purging- entry an hour old for one cut short.
        (void)::utimensat(AT_FDCWD, claimed.c_str(), nullptr, 0);
        changed = true;
      }
      std::error_code ec;
      std::filesystem::remove_all(claimed, ec);
      if (ec && ec != std::errc::no_such_file_or_directory) {
        // The others are still purged; this one stays for an operator, named in the report.
        report.errors.push_back(
            std::string(FilesystemStatus("cannot remove", claimed, ec).message()));
        changed = true;
        continue;
      }
      changed = true;
    }
    report.freed_bytes += e.bytes;
    report.removed.push_back(std::move(e));
  }
  if (changed) (void)FsyncPath(dir, true);
  return report;
}

absl::StatusOr<std::vector<Registry::TrashEntry>> Registry::ListTrash(
    const std::function<bool(const std::string&)>& may_see) const {
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  const std::string dir = root_ + "/trash";
  absl::StatusOr<std::vector<std::string>> names = ListDir(dir);  // not the .purging- ones
  if (!names.ok()) return names.status();
  std::vector<TrashEntry> out;
  for (const std::string& name : *names) {
    std::optional<TrashEntry> e = ParseTrashName(name);
    struct stat st;
    if (!e || !may_see(e->site_id) || ::lstat((dir + "/" + name).c_str(), &st) != 0 ||
        !S_ISDIR(st.st_mode)) {
      continue;
    }
    const std::optional<uint64_t> bytes = TreeBytes(dir + "/" + name);
    if (!bytes) continue;  // not DeleteSite's
    e->bytes = *bytes;
    out.push_back(*std::move(e));
  }
  std::sort(out.begin(), out.end(),
            [](const TrashEntry& a, const TrashEntry& b) { return a.deleted_at > b.deleted_at; });
  return out;
}

absl::StatusOr<std::string> Registry::UndeleteSite(const std::string& trash_name) {
  std::optional<TrashEntry> e = ParseTrashName(trash_name);
  if (!e) {
    return absl::InvalidArgumentError(absl::StrCat(
        "trash_name: '", trash_name.substr(0, 100),
        "' is not a deleted site's name (<site_id>.<UTC time>.<random>, as DeleteSite and "
        "ListTrash give it)"));
  }
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  const std::string from = root_ + "/trash/" + trash_name;
  struct stat st;
  if (::lstat(from.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) {
    return absl::NotFoundError(absl::StrCat("no deleted site trash/", trash_name,
                                            " (purged, undeleted already, or never there)"));
  }
  // Its history says which site it was: a directory renamed by hand is not put back as another.
  absl::StatusOr<std::vector<std::string>> configs = ListDir(from + "/site/_", true);
  if (!configs.ok()) return configs.status();
  std::optional<uint64_t> newest;
  for (const std::string& name : *configs) {
    if (std::optional<uint64_t> v = ParseVersionFileName(name); v && (!newest || *v > *newest)) {
      newest = v;
    }
  }
  if (!newest) {
    return absl::FailedPreconditionError(
        absl::StrCat("trash/", trash_name, " holds no site configuration: not a whole site"));
  }
  const std::string config = absl::StrCat(from, "/site/_/", VersionFileName(*newest));
  absl::StatusOr<std::string> bytes = ReadFile(config);
  if (!bytes.ok()) return bytes.status();
  absl::StatusOr<v1::StoredArtifact> art =
      Decode(*bytes, absl::StrCat("trash/", trash_name, "/site/_/", VersionFileName(*newest)));
  if (!art.ok()) return art.status();
  if (art->metadata().site_id() != e->site_id) {
    return absl::FailedPreconditionError(
        absl::StrCat("trash/", trash_name, " holds site '", art->metadata().site_id().substr(0, 64),
                     "', not '", e->site_id, "' (renamed by hand?): move it back by hand"));
  }
  if (absl::Status s = MkdirP(root_ + "/sites"); !s.ok()) return s;
  const std::string to = SiteDir(e->site_id);
  // RENAME_NOREPLACE: a site created under the id since (by any replica) is never replaced,
  // not even an empty directory of it.
  int rc = ::renameat2(AT_FDCWD, from.c_str(), AT_FDCWD, to.c_str(), RENAME_NOREPLACE);
  // NFS and CephFS take no rename flags. A plain rename() replaces only an empty directory, and
  // a site's never is (site/_ holds its configuration): ENOTEMPTY / EEXIST all the same.
  if (rc != 0 && errno == EINVAL) rc = ::rename(from.c_str(), to.c_str());
  if (rc != 0) {
    if (errno == EEXIST || errno == ENOTEMPTY) {
      return absl::AlreadyExistsError(
          absl::StrCat("site '", e->site_id,
                       "' exists: a site was created under the id since it was deleted "
                       "(delete or rename that one first)"));
    }
    if (errno == ENOENT) {
      return absl::NotFoundError(
          absl::StrCat("no deleted site trash/", trash_name, " (purged or undeleted meanwhile)"));
    }
    return ErrnoStatus("cannot move back", from);
  }
  // Readers' caches see a new directory (its stamp and refs go by the file identities).
  (void)::utimensat(AT_FDCWD, to.c_str(), nullptr, 0);
  (void)FsyncPath(root_ + "/trash", true);
  (void)FsyncPath(root_ + "/sites", true);
  return e->site_id;
}

namespace {

// SIGBUS guard for mapped blobs (see MappedBlob). The handler reads only these atomics and
// calls mmap, which is a plain system call: no locks, no allocation.
constexpr uintptr_t kGuardReserved = 1;
struct GuardSlot {
  std::atomic<uintptr_t> begin{0};  // 0: free; kGuardReserved: being filled in
  std::atomic<uintptr_t> end{0};
  std::atomic<bool> damaged{false};
};
// Mappings guarded at once: a server holds one per cached table, and a few more while it loads
// or verifies one. 24 bytes a slot, in pages untouched until used. A mapping beyond them is not
// guarded (MappedBlob::guard_slot -1; the service logs it).
constexpr int kGuardSlots = 65536;
std::array<GuardSlot, kGuardSlots> guard_slots;
struct sigaction previous_sigbus;
uintptr_t guard_page_size = 4096;  // set before the handler is installed
std::once_flag sigbus_once;

void OnSigbus(int sig, siginfo_t* info, void* context) {
  const uintptr_t at = reinterpret_cast<uintptr_t>(info->si_addr);
  if (info->si_code == BUS_ADRERR) {
    for (GuardSlot& slot : guard_slots) {
      const uintptr_t begin = slot.begin.load(std::memory_order_acquire);
      if (begin <= kGuardReserved || at < begin) continue;
      const uintptr_t end = slot.end.load(std::memory_order_acquire);
      // The slot may have been freed and claimed by another mapping between the two loads: its
      // begin would then differ (a new end is written before its begin).
      if (at >= end || slot.begin.load(std::memory_order_acquire) != begin) continue;
      // Marked before the zero page appears: another thread may read that page without faulting,
      // and must find the blob damaged when it checks.
      slot.damaged.store(true, std::memory_order_seq_cst);
      const uintptr_t page_size = guard_page_size;
      void* page = reinterpret_cast<void*>(at & ~(page_size - 1));
      // The read resumes on a zero page; the reader sees damaged() and drops what it read.
      if (::mmap(page, page_size, PROT_READ, MAP_FIXED | MAP_PRIVATE | MAP_ANONYMOUS, -1, 0) !=
          MAP_FAILED) {
        return;
      }
      break;
    }
  }
  // Not a blob's page: what the process did before (by default, die with a core dump). Returning
  // re-runs the faulting instruction under that disposition.
  if ((previous_sigbus.sa_flags & SA_SIGINFO) != 0 && previous_sigbus.sa_sigaction != nullptr) {
    previous_sigbus.sa_sigaction(sig, info, context);
    return;
  }
  ::sigaction(SIGBUS, &previous_sigbus, nullptr);
}

int GuardMapping(const void* data, size_t size) {
  std::call_once(sigbus_once, [] {
    guard_page_size = static_cast<uintptr_t>(::sysconf(_SC_PAGESIZE));
    struct sigaction action = {};
    action.sa_sigaction = OnSigbus;
    action.sa_flags = SA_SIGINFO | SA_NODEFER;
    sigemptyset(&action.sa_mask);
    ::sigaction(SIGBUS, &action, &previous_sigbus);
  });
  const uintptr_t begin = reinterpret_cast<uintptr_t>(data);
  for (int i = 0; i < kGuardSlots; ++i) {
    GuardSlot& slot = guard_slots[i];
    uintptr_t expected = 0;
    // Claimed (kGuardReserved) before its range is written, so that the handler never pairs one
    // mapping's begin with another's end.
    if (slot.begin.load(std::memory_order_relaxed) != 0 ||
        !slot.begin.compare_exchange_strong(expected, kGuardReserved, std::memory_order_acq_rel)) {
      continue;
    }
    slot.damaged.store(false, std::memory_order_relaxed);
    slot.end.store(begin + size, std::memory_order_relaxed);
    slot.begin.store(begin, std::memory_order_release);
    return i;
  }
  return -1;
}

}  // namespace

bool Registry::MappedBlob::damaged() const {
  return guard_slot >= 0 && guard_slots[guard_slot].damaged.load(std::memory_order_acquire);
}

void Registry::MappedBlob::DropResidentPages() const {
  // Harmless if it fails: the pages only stay counted. A read-only shared mapping of a file
  // loses nothing (MADV_DONTNEED on it drops page-table entries, not the file's contents).
  if (data != nullptr) ::madvise(const_cast<uint8_t*>(data), size, MADV_DONTNEED);
}

Registry::MappedBlob::~MappedBlob() {
  // The slot goes first: once unmapped, the addresses may be another mapping's.
  if (guard_slot >= 0) guard_slots[guard_slot].begin.store(0, std::memory_order_release);
  if (data != nullptr) ::munmap(const_cast<uint8_t*>(data), size);
}

absl::StatusOr<std::string> Registry::PutBlob(const std::string& site_id, absl::string_view bytes) {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  if (bytes.empty()) return absl::InvalidArgumentError("blob: empty");
  const std::string sha = Hex(Sha256(bytes));
  if (absl::Status s = CheckRoot(); !s.ok()) return s;
  if (absl::Status s = RequireSiteDirectory(site_id); !s.ok()) return s;
  const std::string dir = SiteDir(site_id) + "/blobs";
  if (absl::Status s = MkdirP(dir); !s.ok()) return s;
  const std::string final_path = dir + "/" + sha + ".bin";
  // A file under this name is trusted only once its content hashes to the name: one damaged on
  // disk (a flipped byte, a truncation) would otherwise be kept forever, and every mapper naming
  // it would fail with DATA_LOSS however often it is retrained.
  // Compared byte for byte in chunks: no copy of a table that may be 100 MB, and a read error
  // (a bad sector) is a damaged copy to replace, where a mapping would raise SIGBUS.
  if (const int fd = ::open(final_path.c_str(), O_RDONLY | O_CLOEXEC); fd >= 0) {
    // Its age renewed first, before the comparison's read of it: PruneSite keeps a young blob
    // that no version names yet (this writer's version, about to be published).
    (void)::futimens(fd, nullptr);
    struct stat st;
    bool same = ::fstat(fd, &st) == 0 && static_cast<size_t>(st.st_size) == bytes.size();
    std::vector<char> chunk(1 << 20);
    for (size_t at = 0; same && at < bytes.size();) {
      const ssize_t n = ::pread(fd, chunk.data(), std::min(chunk.size(), bytes.size() - at),
                                static_cast<off_t>(at));
      if (n < 0 && errno == EINTR) continue;
      same = n > 0 && std::memcmp(chunk.data(), bytes.data() + at, static_cast<size_t>(n)) == 0;
      at += n > 0 ? static_cast<size_t>(n) : 0;
    }
    ::close(fd);
    if (same) return sha;
  }
  // Absent or damaged: rename() a synced temp file over the name. Never rewritten in place, since
  // readers may have the old file mapped; they keep its inode. Replacing a good copy that another
  // writer put there meanwhile is harmless: the bytes are the same.
  thread_local std::mt19937_64 rng(std::random_device{}());
  const std::string tmp = absl::StrFormat("%s/.tmp-%d-%016x", dir, ::getpid(), rng());
  if (absl::Status s = WriteFileSynced(tmp, bytes); !s.ok()) return s;
  if (::rename(tmp.c_str(), final_path.c_str()) != 0) {
    absl::Status s = ErrnoStatus("cannot publish blob", final_path);
    ::unlink(tmp.c_str());
    return s;
  }
  if (absl::Status s = FsyncPath(dir, true); !s.ok()) return s;
  return sha;
}

absl::StatusOr<std::shared_ptr<const Registry::MappedBlob>> Registry::MapBlob(
    const std::string& site_id, const std::string& sha256_hex) const {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  if (!IsSha256Hex(sha256_hex)) {
    return absl::DataLossError(absl::StrCat("blob reference '", sha256_hex, "' is not a SHA-256"));
  }
  const std::string path = BlobPath(site_id, sha256_hex);
  off_t size = 0;
  absl::StatusOr<int> opened = OpenRegularFile(path, &size);
  if (!opened.ok()) {
    if (absl::IsNotFound(opened.status())) {
      return absl::DataLossError(absl::StrCat("missing blob ", path));
    }
    return opened.status();
  }
  const int fd = *opened;
  if (size <= 0) {
    ::close(fd);
    return absl::DataLossError(absl::StrCat("empty or unreadable blob ", path));
  }
  void* addr = ::mmap(nullptr, static_cast<size_t>(size), PROT_READ, MAP_SHARED, fd, 0);
  ::close(fd);
  if (addr == MAP_FAILED) return ErrnoStatus("cannot map", path);
  auto blob = std::make_shared<MappedBlob>();
  blob->data = static_cast<const uint8_t*>(addr);
  blob->size = static_cast<size_t>(size);
  blob->path = path;
  blob->guard_slot = GuardMapping(addr, blob->size);
  const absl::string_view view(reinterpret_cast<const char*>(blob->data), blob->size);
  if (Hex(Sha256(view)) != sha256_hex || blob->damaged()) {
    return absl::DataLossError(absl::StrCat("blob ", path, " does not match its checksum"));
  }
  return std::shared_ptr<const MappedBlob>(std::move(blob));
}

}  // namespace roadcalib::server
