/* The interactive API docs at /docs: Swagger UI (served by the API from the fastapi-offline package,
 * nothing from a CDN) over this API's own /openapi.json. A file of its own, not an inline script, so
 * the page keeps the dashboard's Content-Security-Policy (this origin only). */
"use strict";

window.ui = SwaggerUIBundle({
  url: new URL("openapi.json", document.baseURI).href,
  dom_id: "#swagger-ui",
  layout: "BaseLayout",
  deepLinking: true,
  showExtensions: true,
  showCommonExtensions: true,
  validatorUrl: null, // no badge fetched from elsewhere
  presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
});
