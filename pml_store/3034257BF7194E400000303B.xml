<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sgtin:0614141.812345.12347 - medium carton (same SKU as ...303A), 120 x 80 x 60 mm -->
<PML>
  <EPC>3034257BF7194E400000303B</EPC>
  <VAL LABEL="LENGTH" UNIT="mm">120</VAL>
  <VAL LABEL="WIDTH" UNIT="mm">80</VAL>
  <VAL LABEL="HEIGHT" UNIT="mm">60</VAL>
</PML>
