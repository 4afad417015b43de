/* tvrtpguard: teleview's RTP gate in front of a receiver's jitter buffer, in C.
 *
 * The same rules as teleview.transport.guard.RtpGuard.check (the Python reference, and the oracle of
 * tests/test_transport_guard_native.py): only well-formed RTP (RFC 3550 section 5.1: V=2, a 12-byte header plus
 * 4 bytes per CSRC and at least one byte after it) of payload type `pt` from the current SSRC passes; the gate
 * follows a new SSRC only when the current one has been silent for `switch-after` ns (a restarted sender).
 * Everything else is dropped and counted by reason in the read-only `stats` structure, with the address the
 * current SSRC's packets come from (udpsrc's GstNetAddressMeta), where keyframe requests go.
 *
 * Why C: the gate sees every packet. As a Python pad probe each packet had to take the GIL, and the ~130 packets
 * of a 720p keyframe waited behind the node's other Python threads: 11 ms in transit instead of 4 ms
 * (benchmarks/results/transport.json). Here no packet touches Python.
 *
 * Built by `make native` (the Makefile's setup) into libgsttvrtpguard.so next to this file; teleview.transport.gst
 * puts this folder on GST_PLUGIN_PATH. Licensed like teleview (Apache-2.0).
 */
#include <gio/gio.h>
#include <gst/base/gstbasetransform.h>
#include <gst/gst.h>
#include <gst/net/gstnetaddressmeta.h>
#include <time.h>

#define PACKAGE "teleview"
#define VERSION "0.1"

typedef struct {
  GstBaseTransform parent;
  guint pt;
  guint64 switch_after_ns;
  gboolean locked;
  guint32 ssrc;
  guint64 last_ns, locked_ns;
  guint64 not_rtp, truncated, payload_type, foreign_ssrc, ssrc_changes, passed;
  gchar *sender_host;
  gint sender_port;
} TvRtpGuard;

typedef struct {
  GstBaseTransformClass parent_class;
} TvRtpGuardClass;

G_DEFINE_TYPE (TvRtpGuard, tv_rtp_guard, GST_TYPE_BASE_TRANSFORM);

enum { PROP_0, PROP_PT, PROP_SWITCH_AFTER, PROP_STATS };

static GstStaticPadTemplate sink_template =
    GST_STATIC_PAD_TEMPLATE ("sink", GST_PAD_SINK, GST_PAD_ALWAYS, GST_STATIC_CAPS_ANY);
static GstStaticPadTemplate src_template =
    GST_STATIC_PAD_TEMPLATE ("src", GST_PAD_SRC, GST_PAD_ALWAYS, GST_STATIC_CAPS_ANY);

/* CLOCK_MONOTONIC in ns: Python's time.monotonic_ns() on Linux, so `locked_ns` compares with it */
static guint64
mono_ns (void)
{
  struct timespec ts;
  clock_gettime (CLOCK_MONOTONIC, &ts);
  return (guint64) ts.tv_sec * 1000000000ull + (guint64) ts.tv_nsec;
}

static void
remember_sender (TvRtpGuard * g, GstBuffer * buf)
{
  GstNetAddressMeta *meta = gst_buffer_get_net_address_meta (buf);
  g_free (g->sender_host);
  g->sender_host = NULL;
  g->sender_port = 0;
  if (meta != NULL && meta->addr != NULL && G_IS_INET_SOCKET_ADDRESS (meta->addr)) {
    GInetSocketAddress *sa = G_INET_SOCKET_ADDRESS (meta->addr);
    g->sender_host = g_inet_address_to_string (g_inet_socket_address_get_address (sa));
    g->sender_port = g_inet_socket_address_get_port (sa);
  }
}

static GstFlowReturn
tv_rtp_guard_transform_ip (GstBaseTransform * bt, GstBuffer * buf)
{
  TvRtpGuard *g = (TvRtpGuard *) bt;
  guint8 h[12];
  gsize size = gst_buffer_get_size (buf);
  gsize got = gst_buffer_extract (buf, 0, h, MIN (size, sizeof h));
  guint cc;
  guint32 ssrc;
  guint64 now;

  GST_OBJECT_LOCK (g);
  if (got < 2 || (h[0] >> 6) != 2) {
    g->not_rtp++;
    goto drop;
  }
  cc = h[0] & 0x0F;
  if (size < 12 + 4 * cc + 1 || got < 12) {
    g->truncated++;
    goto drop;
  }
  if ((h[1] & 0x7F) != g->pt) {
    g->payload_type++;
    goto drop;
  }
  ssrc = GST_READ_UINT32_BE (h + 8);
  now = mono_ns ();
  if (!g->locked || ssrc != g->ssrc) {
    if (g->locked && now - g->last_ns < g->switch_after_ns) {
      g->foreign_ssrc++;
      goto drop;
    }
    if (g->locked)
      g->ssrc_changes++;
    g->locked = TRUE;
    g->ssrc = ssrc;
    g->locked_ns = now;
    remember_sender (g, buf);
  }
  g->last_ns = now;
  g->passed++;
  GST_OBJECT_UNLOCK (g);
  return GST_FLOW_OK;

drop:
  GST_OBJECT_UNLOCK (g);
  return GST_BASE_TRANSFORM_FLOW_DROPPED;
}

static GstStructure *
make_stats (TvRtpGuard * g)
{
  GstStructure *s;
  GST_OBJECT_LOCK (g);
  s = gst_structure_new ("tvrtpguard-stats",
      "not_rtp", G_TYPE_UINT64, g->not_rtp,
      "truncated", G_TYPE_UINT64, g->truncated,
      "payload_type", G_TYPE_UINT64, g->payload_type,
      "foreign_ssrc", G_TYPE_UINT64, g->foreign_ssrc,
      "ssrc_changes", G_TYPE_UINT64, g->ssrc_changes,
      "passed", G_TYPE_UINT64, g->passed,
      "locked", G_TYPE_BOOLEAN, g->locked,
      "ssrc", G_TYPE_UINT, g->ssrc,
      "locked_ns", G_TYPE_UINT64, g->locked_ns,
      "sender_port", G_TYPE_INT, g->sender_port, NULL);
  if (g->sender_host != NULL)
    gst_structure_set (s, "sender_host", G_TYPE_STRING, g->sender_host, NULL);
  GST_OBJECT_UNLOCK (g);
  return s;
}

static void
tv_rtp_guard_set_property (GObject * obj, guint id, const GValue * v, GParamSpec * ps)
{
  TvRtpGuard *g = (TvRtpGuard *) obj;
  GST_OBJECT_LOCK (g);
  switch (id) {
    case PROP_PT:
      g->pt = g_value_get_uint (v);
      break;
    case PROP_SWITCH_AFTER:
      g->switch_after_ns = g_value_get_uint64 (v);
      break;
    default:
      G_OBJECT_WARN_INVALID_PROPERTY_ID (obj, id, ps);
  }
  GST_OBJECT_UNLOCK (g);
}

static void
tv_rtp_guard_get_property (GObject * obj, guint id, GValue * v, GParamSpec * ps)
{
  TvRtpGuard *g = (TvRtpGuard *) obj;
  switch (id) {
    case PROP_PT:
      g_value_set_uint (v, g->pt);
      break;
    case PROP_SWITCH_AFTER:
      g_value_set_uint64 (v, g->switch_after_ns);
      break;
    case PROP_STATS:
      g_value_take_boxed (v, make_stats (g));
      break;
    default:
      G_OBJECT_WARN_INVALID_PROPERTY_ID (obj, id, ps);
  }
}

static void
tv_rtp_guard_finalize (GObject * obj)
{
  g_free (((TvRtpGuard *) obj)->sender_host);
  G_OBJECT_CLASS (tv_rtp_guard_parent_class)->finalize (obj);
}

static void
tv_rtp_guard_class_init (TvRtpGuardClass * klass)
{
  GObjectClass *oc = G_OBJECT_CLASS (klass);
  GstElementClass *ec = GST_ELEMENT_CLASS (klass);
  GstBaseTransformClass *bc = GST_BASE_TRANSFORM_CLASS (klass);

  oc->set_property = tv_rtp_guard_set_property;
  oc->get_property = tv_rtp_guard_get_property;
  oc->finalize = tv_rtp_guard_finalize;
  g_object_class_install_property (oc, PROP_PT,
      g_param_spec_uint ("pt", "Payload type", "The only RTP payload type that passes", 0, 127, 96,
          G_PARAM_READWRITE | G_PARAM_STATIC_STRINGS));
  g_object_class_install_property (oc, PROP_SWITCH_AFTER,
      g_param_spec_uint64 ("switch-after", "Switch after",
          "ns of silence from the current SSRC after which a new SSRC is followed", 0, G_MAXUINT64,
          500 * GST_MSECOND, G_PARAM_READWRITE | G_PARAM_STATIC_STRINGS));
  g_object_class_install_property (oc, PROP_STATS,
      g_param_spec_boxed ("stats", "Statistics",
          "Dropped packets by reason, packets passed, the locked SSRC and where it comes from",
          GST_TYPE_STRUCTURE, G_PARAM_READABLE | G_PARAM_STATIC_STRINGS));

  gst_element_class_add_static_pad_template (ec, &sink_template);
  gst_element_class_add_static_pad_template (ec, &src_template);
  gst_element_class_set_static_metadata (ec, "teleview RTP guard", "Filter/Network/RTP",
      "Passes well-formed RTP of one payload type from one sender; drops and counts the rest", "teleview");
  bc->transform_ip = tv_rtp_guard_transform_ip;
  bc->transform_ip_on_passthrough = TRUE;
}

static void
tv_rtp_guard_init (TvRtpGuard * g)
{
  g->pt = 96;
  g->switch_after_ns = 500 * GST_MSECOND;
  gst_base_transform_set_passthrough (GST_BASE_TRANSFORM (g), TRUE);
  gst_base_transform_set_in_place (GST_BASE_TRANSFORM (g), TRUE);
}

static gboolean
plugin_init (GstPlugin * plugin)
{
  return gst_element_register (plugin, "tvrtpguard", GST_RANK_NONE, tv_rtp_guard_get_type ());
}

GST_PLUGIN_DEFINE (GST_VERSION_MAJOR, GST_VERSION_MINOR, tvrtpguard,
    "teleview's RTP gate (teleview.transport.guard)", plugin_init, VERSION, "Apache 2.0", PACKAGE,
    "teleview: src/teleview/transport/native")
