// Who is signed in ({name, role} from GET /api/me) and what that role may do.

export const session = { me: null };

// Operators and admins may create studies, pause/resume/stop them and upload records.
export function canOperate() {
  return !!session.me && ["operator", "admin"].includes(session.me.role);
}
