//! Who is on the other end of a connection (SO_PEERCRED) and what they may do
//! (docs/protocol.md): members of `socket.readonly_group` get `status` and `subscribe`
//! only, unless they are root or the daemon's own user.

use crate::config::SocketConfig;

/// A peer's credentials as the kernel reports them at connect time, plus its
/// supplementary groups.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Peer {
    pub uid: u32,
    pub gid: u32,
    pub pid: Option<i32>,
    /// Every group the peer is in (primary included).
    pub groups: Vec<u32>,
}

impl Peer {
    /// From the credentials of a connected stream.
    pub fn from_stream(stream: &tokio::net::UnixStream) -> std::io::Result<Peer> {
        let cred = stream.peer_cred()?;
        let (uid, gid, pid) = (cred.uid(), cred.gid(), cred.pid());
        let mut groups = pid
            .and_then(process_groups)
            .unwrap_or_else(|| user_groups(uid, gid));
        if !groups.contains(&gid) {
            groups.push(gid);
        }
        Ok(Peer {
            uid,
            gid,
            pid,
            groups,
        })
    }
}

/// The supplementary groups of a live process, from `/proc/PID/status`.
fn process_groups(pid: i32) -> Option<Vec<u32>> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with("Groups:"))?;
    line["Groups:".len()..]
        .split_whitespace()
        .map(|g| g.parse().ok())
        .collect()
}

/// The groups of a user from the group database (when the process is gone).
fn user_groups(uid: u32, gid: u32) -> Vec<u32> {
    use nix::unistd::{getgrouplist, Gid, Uid, User};
    let Ok(Some(user)) = User::from_uid(Uid::from_raw(uid)) else {
        return vec![gid];
    };
    let Ok(name) = std::ffi::CString::new(user.name) else {
        return vec![gid];
    };
    getgrouplist(&name, Gid::from_raw(gid))
        .map(|g| g.into_iter().map(|g| g.as_raw()).collect())
        .unwrap_or_else(|_| vec![gid])
}

/// What a peer may ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Every command.
    Full,
    /// `status` and `subscribe` only.
    ReadOnly,
}

/// The socket's access rule (docs/service.md, "Permissions").
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AccessPolicy {
    /// `socket.readonly_group` resolved; `None` = everyone who can connect gets
    /// [`Access::Full`].
    pub readonly_gid: Option<u32>,
    /// The daemon's own uid.
    pub daemon_uid: u32,
    /// Root and the daemon's user keep full access even when in the read-only
    /// group (the default; tests turn it off to exercise the rule as root).
    pub exempt_privileged: bool,
}

impl AccessPolicy {
    /// From `[socket]`: resolves `readonly_group`, naming it if it does not exist.
    pub fn from_config(cfg: &SocketConfig) -> Result<Self, GroupError> {
        let readonly_gid = if cfg.readonly_group.is_empty() {
            None
        } else {
            Some(lookup_group(&cfg.readonly_group, "socket.readonly_group")?)
        };
        Ok(Self {
            readonly_gid,
            daemon_uid: nix::unistd::geteuid().as_raw(),
            exempt_privileged: true,
        })
    }

    /// Everyone full access.
    pub fn open() -> Self {
        Self {
            readonly_gid: None,
            daemon_uid: nix::unistd::geteuid().as_raw(),
            exempt_privileged: true,
        }
    }

    /// The rule itself, pure.
    pub fn access(&self, uid: u32, groups: &[u32]) -> Access {
        let Some(ro) = self.readonly_gid else {
            return Access::Full;
        };
        if self.exempt_privileged && (uid == 0 || uid == self.daemon_uid) {
            return Access::Full;
        }
        if groups.contains(&ro) {
            Access::ReadOnly
        } else {
            Access::Full
        }
    }
}

/// Why a group a config key names could not be resolved.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GroupError {
    #[error("{key}: group `{name}` does not exist")]
    NoSuchGroup { key: String, name: String },
    #[error("{key}: cannot look up group `{name}`: {errno}")]
    Lookup {
        key: String,
        name: String,
        errno: nix::errno::Errno,
    },
}

/// A group's gid by name; the error names the group and the config key.
pub fn lookup_group(name: &str, key: &str) -> Result<u32, GroupError> {
    match nix::unistd::Group::from_name(name) {
        Ok(Some(g)) => Ok(g.gid.as_raw()),
        Ok(None) => Err(GroupError::NoSuchGroup {
            key: key.into(),
            name: name.into(),
        }),
        Err(errno) => Err(GroupError::Lookup {
            key: key.into(),
            name: name.into(),
            errno,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readonly_group_members_are_limited_unless_privileged() {
        let p = AccessPolicy {
            readonly_gid: Some(100),
            daemon_uid: 999,
            exempt_privileged: true,
        };
        assert_eq!(p.access(1000, &[1000, 100]), Access::ReadOnly);
        assert_eq!(p.access(1000, &[1000, 20]), Access::Full);
        assert_eq!(p.access(0, &[0, 100]), Access::Full);
        assert_eq!(p.access(999, &[999, 100]), Access::Full);
        let strict = AccessPolicy {
            exempt_privileged: false,
            ..p.clone()
        };
        assert_eq!(strict.access(0, &[0, 100]), Access::ReadOnly);
        assert_eq!(strict.access(999, &[100]), Access::ReadOnly);
        let open = AccessPolicy {
            readonly_gid: None,
            ..p
        };
        assert_eq!(open.access(1000, &[100]), Access::Full);
    }

    #[test]
    fn unknown_groups_are_named() {
        let e = lookup_group("no-such-group-msmd", "socket.group")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no-such-group-msmd") && e.contains("socket.group"),
            "{e}"
        );
        assert_eq!(lookup_group("root", "socket.group").unwrap(), 0);
    }

    #[test]
    fn this_process_groups_are_read() {
        let me = std::process::id() as i32;
        let mut groups = process_groups(me).unwrap();
        let mut expect: Vec<u32> = nix::unistd::getgroups()
            .unwrap()
            .iter()
            .map(|g| g.as_raw())
            .collect();
        groups.sort_unstable();
        expect.sort_unstable();
        assert_eq!(groups, expect);
        let egid = nix::unistd::getegid().as_raw();
        let users = user_groups(nix::unistd::getuid().as_raw(), egid);
        assert!(users.contains(&egid), "{users:?}");
    }
}
